category: towel
plans:
  - id: fold
    steps: []
