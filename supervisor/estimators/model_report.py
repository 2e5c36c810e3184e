"""The model-based estimate's reports, typed: the level set's fit and its lookahead."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

from supervisor.lyapunov import LyapunovReport


@dataclass(frozen=True)
class LevelSetReport:
    """The certified level set's report, and whether it came from the cache."""

    fit: LyapunovReport
    cache: str
    """'hit' or 'miss'."""
    cache_path: str

    @property
    def takeover_margin(self) -> float | None:
        return self.fit.takeover_margin

    @property
    def conservatism(self) -> float:
        return self.fit.conservatism

    def describe(self) -> str:
        r, margin = self.fit, self.fit.takeover_margin
        return (
            f"RoA estimate ({self.cache}): level {r.level:.3g} (decrease {r.level_decrease:.3g}, "
            f"safe box {r.level_safe:.3g}, {r.shrinks} shrink(s) after simulation), holds "
            f"for {r.holds_in_simulation:.2f} of {r.check_samples} sampled states; "
            f"conservatism {r.conservatism:.2f}"
            + ("" if margin is None else f"; certified takeover margin {margin:.3f}")
        )

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self.fit), "cache": self.cache, "cache_path": self.cache_path}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> LevelSetReport:
        names = {f.name for f in fields(LyapunovReport)}
        fit = LyapunovReport(**{k: v for k, v in data.items() if k in names})
        return cls(fit, data["cache"], data["cache_path"])


@dataclass(frozen=True)
class LookaheadReport:
    """The looked-ahead estimate against the simulator (``measure_predicted``)."""

    lookahead: int
    samples: int
    recovered_in_box: float
    inside_in_box: float
    conservatism: float
    precision: float
    precision_converging: float
    level_set_inside_in_box: float
    level_set_conservatism: float
    cache: str

    def describe(self) -> str:
        return (
            f"looked ahead {self.lookahead} guide steps on the model ({self.cache}): holds "
            f"{self.inside_in_box:.3f} of the box against the level set's "
            f"{self.level_set_inside_in_box:.3f}; conservatism {self.conservatism:.2f} (level "
            f"set {self.level_set_conservatism:.2f}), precision {self.precision_converging:.2f}; "
            "the learner's actions are judged by the state they lead to"
        )

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> LookaheadReport:
        return cls(**data)


@dataclass(frozen=True)
class ModelReport:
    """A model-based run's ``roa.json``: the level set, its report, and its lookahead's."""

    estimate: dict[str, Any]
    """The level set, as ``LevelSetEstimate.to_json`` writes it."""
    level_set: LevelSetReport
    lookahead: LookaheadReport | None = None

    def describe(self) -> str:
        lines = [self.level_set.describe()]
        if self.lookahead is not None:
            lines.append(self.lookahead.describe())
        return "\n".join(lines)

    def to_json(self) -> dict[str, Any]:
        out = {"estimator": "model", "estimate": self.estimate, "report": self.level_set.to_json()}
        if self.lookahead is not None:
            out["lookahead"] = self.lookahead.to_json()
        return out

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> ModelReport:
        lookahead = data.get("lookahead")
        return cls(
            data["estimate"],
            LevelSetReport.from_json(data["report"]),
            None if lookahead is None else LookaheadReport.from_json(lookahead),
        )
