"""highway-env (models/evadrive/highway/README.md): env (the simulator adapter: frames, lanes,
the others' prediction), data (training scenes from its episodes), closed_loop (the served
model driving highway-env, `python -m evadrive.closed_loop`) and its report, select (the
headway search on tuning episodes). Imports evaluate, world and contract; never train.
"""
