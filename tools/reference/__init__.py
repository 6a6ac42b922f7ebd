"""PyTorch reference of the OS-AGDO (IROS 2025) and OOAL (CVPR 2024) grounding models.

Written from the facts of docs (parameter names, shapes, formulas, constants) so that the tch
implementation in `plugins/` can be checked number for number, and so that the export scripts
can map published weights onto the same names.
"""
