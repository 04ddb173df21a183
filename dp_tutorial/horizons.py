"""The three horizons of Diffusion Policy (Chi et al., 2023, Sec. II-C, closed-loop action
sequences): observed, predicted and executed steps, and the one rule that ties them (a leaf:
standard library only).

A window of ``pred_horizon`` (T) steps starts ``obs_horizon - 1`` steps in the past, so the
policy sees the ``obs_horizon`` (To) latest observations, and executes ``action_horizon`` (Ta)
actions from the current step on: ``actions[To - 1 : To - 1 + Ta]``. That chunk must fit in
the window.
"""

from __future__ import annotations

from dataclasses import dataclass, fields


@dataclass(frozen=True)
class Horizons:
    """To, Ta and T, checked; the padding a window over an episode needs; the executed chunk."""

    pred_horizon: int = 16  # T: actions predicted per inference; the paper's Push-T choice
    obs_horizon: int = 2  # To: two frames show velocity without a recurrent state
    action_horizon: int = 8  # Ta: executed before replanning (paper: 8 for Push-T)

    def __post_init__(self):
        values = {field.name: getattr(self, field.name) for field in fields(self)}
        bad = {k: v for k, v in values.items() if isinstance(v, bool) or not isinstance(v, int)
               or v < 1}
        if bad:
            raise ValueError("horizons must be integers >= 1, got "
                             + ", ".join(f"{k}={v!r}" for k, v in bad.items()))
        if (chunk := self.executed).stop > self.pred_horizon:
            raise ValueError(f"the executed chunk [obs_horizon - 1, obs_horizon - 1 + "
                             f"action_horizon) = [{chunk.start}, {chunk.stop}) must fit in "
                             f"pred_horizon={self.pred_horizon}")

    @property
    def executed(self) -> slice:
        """Where the executed actions sit in a predicted window: from the current step on."""
        return slice(self.obs_horizon - 1, self.obs_horizon - 1 + self.action_horizon)

    @property
    def pad_before(self) -> int:
        """The first window observes the episode's first frame (older ones repeat it)."""
        return self.obs_horizon - 1

    @property
    def pad_after(self) -> int:
        """Windows may run past the episode's end, where its last action repeats: hold still."""
        return self.action_horizon - 1


def horizon_timeline(horizons: Horizons = Horizons()) -> str:
    """ASCII chart of one window: which steps are observed, predicted and executed."""
    steps = range(-(horizons.obs_horizon - 1), horizons.pred_horizon - horizons.obs_horizon + 1)
    executed = range(0, horizons.action_horizon)
    rows = {
        "time step": "".join(f"{t:>3d}" for t in steps),
        f"observed  (To={horizons.obs_horizon})": "".join("  o" if t <= 0 else "   "
                                                          for t in steps),
        f"predicted (T={horizons.pred_horizon})": "  p" * len(steps),
        f"executed  (Ta={horizons.action_horizon})": "".join("  a" if t in executed else "   "
                                                             for t in steps),
    }
    return "\n".join(f"{name:17s}{cells}".rstrip() for name, cells in rows.items())
