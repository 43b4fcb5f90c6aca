"""What ncactl knows about each supported environment, in one place (numpy only, a leaf).

Sizes, step caps, observation scales, what a score counts and the score thresholds of
docs/method.md section 7. Read by the specs (lattice layout), the environments, the NCA, the
evaluation and the report, which must not import gymnasium or torch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CARTPOLE = "CartPole-v1"
LUNARLANDER = "LunarLander-v3"
BANDIT = "ContextualBandit-v0"
DEFAULT_MAX_STEPS = 2000


def _frozen(values: list[float]) -> np.ndarray:
    array = np.asarray(values, dtype=np.float32)
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)  # eq=False: ndarray fields make == ambiguous
class EnvInfo:
    """Static facts about one supported environment.

    Attributes:
        obs_dim: observation size.
        n_actions: number of discrete actions.
        max_steps: default episode cap (docs/method.md section 4: validation runs up to 2000 steps).
        obs_scale: float32 [obs_dim], read-only. Divide an observation by it
            (``envs.scale_observation``) so typical values lie roughly in [-1, 1].
        success_low: score counted as "training propensity" success (CartPole 150, Lunar 100).
        success_high: score counted as policy success (CartPole 500, LunarLander 200).
        score: what an episode's score is: ``"steps"`` survived or episode ``"return"``.
    """

    obs_dim: int
    n_actions: int
    max_steps: int
    obs_scale: np.ndarray
    success_low: float
    success_high: float
    score: str


# Observation scales: the 99-99.9th percentile of |obs| over 300 random-action episodes and 20
# episodes of a noisy balancing controller (CartPole), 100 random and 60 heuristic / noisy
# heuristic episodes (LunarLander), rounded. CartPole: x and theta use the termination bounds
# 2.4 m and 12 deg = 0.2095 rad; |xdot| q99.9 = 1.8 (max 2.0), |thetadot| q99.9 = 2.7 (max 3.1).
# LunarLander: |x| <= 1.0; y starts near 1.4 (max 1.6); |vx|, |vy| q99 ~ 1.5; |angle| q99 1.7
# on random episodes, < 0.5 when controlled; |angular velocity| q99 2.5; legs are 0/1 flags.
# (Variengien et al. multiplied CartPole observations by [2.0, 0.25, 4.0, 0.15] instead, which
# maps the same ranges to about [-4.8, 4.8] x [-0.5, 0.5] x [-0.84, 0.84] x [-0.45, 0.45].)
# The thresholds are the thesis's (docs/method.md section 7); the bandit's are ours.
CARTPOLE_X_LIMIT = 2.4
"""CartPole's cart position at which an episode terminates (m)."""

ENV_INFO: dict[str, EnvInfo] = {
    CARTPOLE: EnvInfo(obs_dim=4, n_actions=2, max_steps=DEFAULT_MAX_STEPS,
                      obs_scale=_frozen([CARTPOLE_X_LIMIT, 2.0, 0.2095, 3.0]),
                      success_low=150.0, success_high=500.0, score="steps"),
    LUNARLANDER: EnvInfo(obs_dim=8, n_actions=4, max_steps=DEFAULT_MAX_STEPS,
                         obs_scale=_frozen([1.0, 1.5, 1.5, 1.5, 1.5, 2.5, 1.0, 1.0]),
                         success_low=100.0, success_high=200.0, score="return"),
    BANDIT: EnvInfo(obs_dim=4, n_actions=2, max_steps=1, obs_scale=_frozen([1.0, 1.0, 1.0, 1.0]),
                    success_low=0.5, success_high=0.9, score="return"),
}
"""The supported environment ids (in this order) and their facts."""


def env_info(env_id: str) -> EnvInfo:
    """Return the ``EnvInfo`` of ``env_id``; ValueError for an unsupported id."""
    try:
        return ENV_INFO[env_id]
    except KeyError:
        known = ", ".join(sorted(ENV_INFO))
        raise ValueError(f"unknown environment {env_id!r}; supported: {known}") from None


END_CAUSES = ("cap", "cart", "pole", "ended", "overflow")
"""How an episode ended (:func:`end_causes`): ``cap`` = truncated at the step cap; CartPole:
``cart`` = the cart left the track (|x| > 2.4), ``pole`` = the pole fell (|theta| > 12 deg);
other environments: ``ended`` = terminated; ``overflow`` = stopped because its lattice overflowed
(the ES option ``es.overflow_ends``, set by the evaluation loop)."""


def end_causes(env_id: str, final_obs: np.ndarray, terminated: np.ndarray) -> np.ndarray:
    """How each episode ended, from its final observation.

    Args:
        final_obs: [..., obs_dim] the observation each episode ended on (unscaled).
        terminated: bool [...], True where the episode terminated (False: cut at the cap).
    Returns:
        str [...], one of :data:`END_CAUSES` per episode. A CartPole episode that ends with both
        bounds crossed counts as ``cart``.
    """
    terminated = np.asarray(terminated, dtype=bool)
    if env_id != CARTPOLE:
        return np.where(terminated, "ended", "cap")
    off_track = np.abs(np.asarray(final_obs)[..., 0]) > CARTPOLE_X_LIMIT
    return np.where(terminated, np.where(off_track, "cart", "pole"), "cap")
