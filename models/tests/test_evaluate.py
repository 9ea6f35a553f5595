"""evaluate's statistics on hand-made inputs."""
import numpy as np

from evadrive.evaluate.critic_rank import within_scene_auc
from evadrive.evaluate.scores import _auc


def test_within_scene_auc_ranks_inside_each_scene_only():
    """Scenes ranked perfectly inside but offset against each other: within-scene AUC 1, pooled
    below 1; scenes with one class are left out of the within-scene mean, a reversed scene
    counts as 0."""
    a = (np.array([0.1, 0.2, 0.3]), np.array([False, False, True]))      # passes score 0.3
    b = (np.array([0.6, 0.7, 0.8]), np.array([False, True, True]))       # fails score 0.6
    same = (np.array([0.5, 0.5]), np.array([True, True]))
    assert within_scene_auc([a, b, same]) == (1.0, 2)
    assert _auc([a, b, same]) < 0.9
    rev = (np.array([0.9, 0.1]), np.array([False, True]))
    assert within_scene_auc([a, rev]) == (0.5, 2)
    assert np.isnan(within_scene_auc([same])[0])
