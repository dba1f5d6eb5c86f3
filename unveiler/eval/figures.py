"""The evaluation's figures and selection overlays, drawn from what they are handed.

Plots take an :class:`EvalResult` (summaries, bound checks); overlays take
:class:`DecisionSample` values (an observation and the decision made on it). Nothing here runs
the simulator or builds a policy: :func:`unveiler.eval.replay.first_decisions` makes the samples
of a report's overlays. Every file is written atomically.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from unveiler.core.policy_spec import PolicySpec
from unveiler.core.records import write_bytes_atomic
from unveiler.core.types import Decision, Observation
from unveiler.eval.conditions import DENSITIES, OCCLUSIONS, Condition
from unveiler.eval.protocol import EvalResult
from unveiler.eval.tables import density_label


@dataclass(frozen=True)
class DecisionSample:
    """One decision to draw: ``name`` is the file stem (no folder, no suffix)."""

    name: str
    observation: Observation
    decision: Decision


def overlay_name(policy: PolicySpec, condition: str, case_stem: str) -> str:
    """The file stem of a report's overlay: ``<policy>--<condition>--<case>``, the policy by its
    :attr:`~PolicySpec.path_name` (one safe file name: a label with ``/`` or other unsafe
    characters becomes a slug and a hash of the label, secrets redacted)."""
    return f"{policy.path_name}--{condition}--{case_stem}"


def write_overlays(samples: Sequence[DecisionSample], folder: Path) -> list[Path]:
    """One PNG per sample, ``folder/<name>.png`` (:func:`unveiler.overlay.decision_overlay`)."""
    from unveiler.overlay import write_overlay

    return [write_overlay(folder / f"{s.name}.png", s.observation, s.decision) for s in samples]


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_completion(result: EvalResult, path: Path) -> Path:
    """Completion against density, one line per method, a panel per occlusion level."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(OCCLUSIONS), figsize=(10, 3.8), sharey=True)
    names = {c.name for c in result.plan.conditions}
    for ax, occlusion in zip(axes, OCCLUSIONS):
        for p in result.plan.policies:
            xs, ys, lo, hi = [], [], [], []
            for k, density in enumerate(DENSITIES):
                name = Condition(density, occlusion).name
                if name not in names:
                    continue
                s = result.summaries[(p.label, name)]
                xs.append(k)
                ys.append(100 * s.completion)
                lo.append(100 * (s.completion - s.completion_ci[0]))
                hi.append(100 * (s.completion_ci[1] - s.completion))
            if xs:
                ax.errorbar(xs, ys, yerr=[lo, hi], marker="o", capsize=3, label=p.label)
        ax.set_xticks(range(len(DENSITIES)), [density_label(d) for d in DENSITIES])
        ax.set_xlabel("objects")
        ax.set_title(f"{occlusion} occlusion")
        ax.set_ylim(0, 105)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("task completion % (95% CI)")
    handles, labels = next(((h, lab) for h, lab in (ax.get_legend_handles_labels() for ax in axes) if h), ([], []))
    if handles:
        axes[-1].legend(handles, labels, fontsize=7, loc="lower left")
    return _save(fig, path)


def plot_decomposition(result: EvalResult, path: Path) -> Path:
    """eps_sel of each method and eps_exec of its executor, per condition."""
    plt = _pyplot()
    conditions = result.plan.conditions
    policies = [p for p in result.plan.policies if any((p.label, c.name) in result.bounds for c in conditions)]
    fig, ax = plt.subplots(figsize=(11, 4))
    width = 0.8 / max(1, 2 * len(policies))
    for j, p in enumerate(policies):
        for k, (field, hatch) in enumerate((("eps_sel", None), ("eps_exec", "//"))):
            values: list[float] = []
            errors: list[list[float]] = [[], []]
            for c in conditions:
                b = result.bounds.get((p.label, c.name))
                if b is None:
                    values.append(np.nan)
                    errors[0].append(0.0)
                    errors[1].append(0.0)
                    continue
                v, ci = (b.eps_sel.value, b.eps_sel.ci) if field == "eps_sel" else (b.eps_exec, b.eps_exec_ci)
                values.append(100 * v)
                errors[0].append(100 * max(0.0, v - ci[0]))
                errors[1].append(100 * max(0.0, ci[1] - v))
            offset = (2 * j + k) * width - 0.4 + width / 2
            ax.bar(
                np.arange(len(conditions)) + offset,
                values,
                width,
                yerr=errors,
                capsize=2,
                hatch=hatch,
                color=f"C{j}",
                alpha=0.9 if k == 0 else 0.5,
                label=f"{p.label}: {field}",
            )
    ax.set_xticks(range(len(conditions)), [c.name for c in conditions])
    ax.set_ylabel("% (95% CI)")
    ax.set_title("eps_sel (steps picking outside the acceptable set) and eps_exec (1 - completion of oracle + executor)")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3, axis="y")
    return _save(fig, path)


def plot_bound(result: EvalResult, path: Path) -> Path:
    """Left side J* - J against the right side of the bound, with intervals, per policy."""
    plt = _pyplot()
    policies = [p for p in result.plan.policies if any((p.label, c.name) in result.bounds for c in result.plan.conditions)]
    fig, axes = plt.subplots(1, max(1, len(policies)), figsize=(3.6 * max(1, len(policies)), 3.8), squeeze=False)
    for ax, p in zip(axes[0], policies):
        names = [c.name for c in result.plan.conditions if (p.label, c.name) in result.bounds]
        for k, name in enumerate(names):
            b = result.bounds[(p.label, name)]
            ax.errorbar(
                k - 0.1,
                100 * b.gap,
                yerr=[[100 * (b.gap - b.gap_ci[0])], [100 * (b.gap_ci[1] - b.gap)]],
                fmt="o",
                color="C3",
                capsize=3,
                label="J* - J" if k == 0 else None,
            )
            ax.errorbar(
                k + 0.1,
                100 * b.bound,
                yerr=[[100 * max(0.0, b.bound - b.bound_ci[0])], [100 * max(0.0, b.bound_ci[1] - b.bound)]],
                fmt="s",
                color="C0",
                capsize=3,
                label="H Delta eps_sel + eps_exec" if k == 0 else None,
            )
            ax.annotate(b.verdict[0].upper(), (k, 2), ha="center", fontsize=8)
        ax.set_xticks(range(len(names)), names, rotation=45, ha="right", fontsize=7)
        ax.set_title(p.label, fontsize=8)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("% of episodes")
    axes[0][0].legend(fontsize=7)
    fig.suptitle("bound check (H = holds, V = violated, I = inconclusive)", fontsize=9)
    return _save(fig, path)


def _save(fig: Any, path: Path) -> Path:
    plt = _pyplot()

    fig.tight_layout()
    buffer = io.BytesIO()
    try:
        fig.savefig(buffer, format="png", dpi=110)
    finally:
        plt.close(fig)
    return write_bytes_atomic(path, buffer.getvalue())
