"""The synthetic world the demo trains and is judged on: world (scenes, agents, geometry),
scorer (PDMS and its sub-scores), expert (the proposals the actor imitates), features (a
scene's model inputs), labelled (the splits), scenes (the held-out scene files of
models/scenes). Imports contract only.
"""
