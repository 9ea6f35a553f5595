"""Training (models/evadrive/train/README.md): APO on the synthetic world or highway-env
scenes (apo, with its data and losses; `python -m evadrive.train`), the demo's chain (demo),
the gather critic (critic) and its steps (select_steps), the highway model's chain
(highway_chain), the numeric pins of the chains (reproducible), the training benchmark (bench)
and the critic probe. The top floor: may import every other subpackage; nothing imports it.
"""
