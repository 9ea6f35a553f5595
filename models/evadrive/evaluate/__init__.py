"""The demo's evaluation (models/eval/README.md): `python -m evadrive.evaluate` runs the served
model on the held-out scenes (run), its scores and confidence intervals (scores), the server it
drives (serving), the report and pictures (report), the bf16/f32 comparison (precision), and
the critic's pooled against within-scene AUC per round (critic_rank).
Imports world and contract.
"""
