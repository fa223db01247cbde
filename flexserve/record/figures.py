"""The estimator's figures over a replay: rates, validity, and errors against the plant's truth or
the configured reference surface."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from flexserve.bus.schema import Estimate
from flexserve.estimation.surfaces import MembraneSurface, PlaneSurface
from flexserve.record.gaps import RdtGaps
from flexserve.record.truth import PlantTruth

TRUTH_KEEP_S = 0.5  # truth kept behind the newest estimate (estimates trail their samples by ms)
_TRUTH_FIELDS = ("sample_stamp_ns", "tip_force_nozzle_N", "contact_point_world_m", "normal_world", "in_contact")


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    cos = np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def _summary(values: list[np.ndarray], unit: str, scale: float = 1.0) -> str:
    if not values or not sum(len(v) for v in values):
        return "n/a"
    x = np.concatenate(values) * scale
    return f"rms {np.sqrt(np.mean(x**2)):.3g} {unit}, p95 {np.percentile(x, 95):.3g} {unit} ({len(x)} estimates)"


@dataclass
class ReplayFigures:
    """Accumulates what a replay produced; :meth:`report` prints it."""

    primary: str
    surface: MembraneSurface | PlaneSurface | None = None
    ft_samples: int = 0
    robot_states: int = 0
    gaps: RdtGaps = field(default_factory=RdtGaps)
    first_ns: int | None = None
    last_ns: int | None = None
    estimates: int = 0
    valid: int = 0
    in_contact: int = 0
    reasons: Counter = field(default_factory=Counter)
    notes: list[str] = field(default_factory=list)
    force_error_N: list[np.ndarray] = field(default_factory=list)
    point_error_m: list[np.ndarray] = field(default_factory=list)
    normal_error_deg: list[np.ndarray] = field(default_factory=list)
    reference_error_deg: list[np.ndarray] = field(default_factory=list)
    _truth: list = field(default_factory=list)
    _truth_arrays: dict = field(default_factory=dict)

    def add_samples(self, sample_ns: np.ndarray, rdt_sequence: np.ndarray) -> None:
        self.ft_samples += len(sample_ns)
        self.first_ns = int(sample_ns[0]) if self.first_ns is None else self.first_ns
        self.last_ns = int(sample_ns[-1])
        self.gaps.add(rdt_sequence)

    def add_truth(self, truth: PlantTruth) -> None:
        self._truth.append(truth)

    def _truth_at(self, sample_ns: np.ndarray) -> dict[str, np.ndarray] | None:
        """The truth at these sample times (merging the truth received since the last call)."""
        if self._truth:
            merged = {name: np.concatenate(([self._truth_arrays[name]] if self._truth_arrays else []) + [getattr(t, name) for t in self._truth])
                      for name in _TRUTH_FIELDS}
            self._truth.clear()
            keep = merged["sample_stamp_ns"] >= int(sample_ns[0]) - int(TRUTH_KEEP_S * 1e9)
            self._truth_arrays = {name: value[keep] for name, value in merged.items()}
        if not self._truth_arrays or not len(self._truth_arrays["sample_stamp_ns"]):
            return None
        stamps = self._truth_arrays["sample_stamp_ns"]
        index = np.clip(np.searchsorted(stamps, sample_ns), 0, len(stamps) - 1)
        found = np.abs(stamps[index] - sample_ns) < 1_000_000  # within 1 ms
        if not found.any():
            return None
        out = {name: value[index] for name, value in self._truth_arrays.items()}
        out["in_contact"] = out["in_contact"] & found
        out["found"] = found
        return out

    def add_estimates(self, estimates: list[Estimate]) -> None:
        for e in estimates:
            if e.estimator != self.primary:
                continue
            self.estimates += len(e.valid)
            self.valid += int(e.valid.sum())
            self.in_contact += int((e.in_contact & e.valid).sum())
            self.reasons.update(r for r in e.invalid_reason.tolist() if r)
            touching = e.valid & e.in_contact
            if self.surface is not None and touching.any():
                point = e.contact_point_world[touching]
                reference = np.asarray(self.surface.normal(point[:, 0], point[:, 1]), float).reshape(-1, 3)
                self.reference_error_deg.append(_angle_deg(e.normal_world[touching], reference))
            truth = self._truth_at(e.sample_stamp_ns)
            if truth is None:
                continue
            scored = e.valid & truth["found"]
            self.force_error_N.append(np.linalg.norm(e.tip_force_nozzle[scored] - truth["tip_force_nozzle_N"][scored], axis=1))
            both = touching & truth["in_contact"]
            self.point_error_m.append(np.linalg.norm(e.contact_point_world[both] - truth["contact_point_world_m"][both], axis=1))
            self.normal_error_deg.append(_angle_deg(e.normal_world[both], truth["normal_world"][both]))

    @property
    def recorded_s(self) -> float:
        return 0.0 if self.first_ns is None else (self.last_ns - self.first_ns) * 1e-9

    def report(self, wall_s: float | None = None) -> str:
        span = self.recorded_s
        rate = (lambda count: f"{count / span:.1f} Hz") if span > 0 else (lambda count: "n/a")
        lines = [
            (f"recorded span {span:.2f} s: {self.ft_samples} F/T samples ({rate(self.ft_samples)}, {self.gaps.missing} missing by "
             f"rdt_sequence), {self.robot_states} robot states ({rate(self.robot_states)})"),
            (f"estimator {self.primary!r}: {self.estimates} estimates ({rate(self.estimates)}), "
             f"valid {self.valid / max(self.estimates, 1):.1%}, in contact {self.in_contact / max(self.estimates, 1):.1%}"),
        ]
        if self.reasons:
            lines.append("invalid: " + ", ".join(f"{reason} x{count}" for reason, count in self.reasons.most_common()))
        lines += [f"note: {note}" for note in self.notes]
        if self.force_error_N:
            lines.append(f"tip force error vs plant truth: {_summary(self.force_error_N, 'N')}")
            lines.append(f"contact point error vs plant truth: {_summary(self.point_error_m, 'mm', 1e3)}")
            lines.append(f"normal error vs plant truth: {_summary(self.normal_error_deg, 'deg')}")
        if self.reference_error_deg:
            lines.append(f"normal error vs the configured reference surface: {_summary(self.reference_error_deg, 'deg')}")
        if wall_s is not None and wall_s > 0:
            lines.append(f"replayed in {wall_s:.2f} s: {span / wall_s:.1f} x real time")
        return "\n".join(lines)
