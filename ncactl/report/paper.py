"""The thesis's published numbers (Tables I-V); its score thresholds are ``ncactl.env_facts``'s.

Printed beside the reproduction's numbers in every table; never used to compute anything.
"""

from __future__ import annotations

from typing import Final

from ncactl.env_facts import CARTPOLE, LUNARLANDER

__all__ = ["LUNARLANDER_NOTES", "PAPER_ROWS", "paper_note", "paper_row"]

# (arch, pretrain, control, env) -> the thesis's row; all CartPole, ten runs each.
PAPER_ROWS: Final[dict[tuple[str, str, str, str], dict]] = {
    ("old", "standard", "ddqn", CARTPOLE): {
        "row": "Old (Tables I, II)",
        "propensity": 80,
        "success": 10,
        "average": 52,
        "std": 30,
    },
    ("new-no-pre-process", "standard", "ddqn", CARTPOLE): {
        "row": "New no pre-processing (Table II)",
        "propensity": 100,
        "success": 60,
        "average": 194,
        "std": 314,
    },
    ("new-no-post-process", "standard", "ddqn", CARTPOLE): {
        "row": "New no post-processing (Table II)",
        "propensity": 100,
        "success": 10,
        "average": 50,
        "std": 41,
    },
    ("new", "standard", "ddqn", CARTPOLE): {
        "row": "New, standard pre-training (Tables I-III)",
        "propensity": 90,
        "success": 90,
        "average": 750,
        "std": 685,
    },
    ("new", "implicit", "ddqn", CARTPOLE): {
        "row": "New, implicit criticality (Tables III, IV)",
        "propensity": 100,
        "success": 100,
        "average": 1198,
        "std": 42,
    },
    ("new", "explicit", "ddqn", CARTPOLE): {
        "row": "New, explicit criticality, DDQN (Tables IV, V)",
        "propensity": 100,
        "success": 100,
        "average": 1364,
        "std": 57,
    },
    ("new", "explicit", "es", CARTPOLE): {
        "row": "New, explicit criticality, neuro-evolution (Table V)",
        "propensity": 100,
        "success": 100,
        "average": 1308,
        "std": 399,
    },
}

# The thesis gives no numbers for LunarLander (Figs. 19-20), only these statements.
LUNARLANDER_NOTES: Final[dict[str, str]] = {
    "ddqn": "thesis (Fig. 19): DDQN never learned a policy, no sign of improvement",
    "es": "thesis (Fig. 20): neuro-evolution improved but no run reached a score of 200",
}


def paper_row(arch: str, pretrain: str, control: str, env: str) -> dict | None:
    """The thesis's numbers for one configuration, or None where it published none.

    Returns:
        A new dict with keys row (the thesis's row name), propensity (%), success (%),
        average (validation score averaged over the curve, then over runs), std.
    """
    row = PAPER_ROWS.get((arch, pretrain, control, env))
    return None if row is None else dict(row)


MLP_NOTE: Final = ("ours, not the thesis's: an MLP control (observation -> 64 -> 64 -> actions by default) "
                   "trained by the same DDQN loop, "
                   "replay, targets and validation as the NCA, showing what the loop itself can do")


def paper_note(env: str, control: str, arch: str = "") -> str | None:
    """The thesis's qualitative statement where it gave no numbers (LunarLander), ours for the mlp
    control row (not the thesis's), else None."""
    if arch == "mlp":
        return MLP_NOTE
    return LUNARLANDER_NOTES.get(control) if env == LUNARLANDER else None
