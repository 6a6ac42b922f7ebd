size: [8, 8]
prompts:
  pick:
    - file: ../../../../etc/passwd
