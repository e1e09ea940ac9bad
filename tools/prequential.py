"""Prequential evaluation of online adaptation: each held-out person's reaches in time order, each
predicted before the model adapts on it (Dawid 1984's prequential principle: every prediction is
out of sample), with the daemon's own adaptation code (``daemon.model.adaptation``).

A reach teaches what the daemon would learn live: its duration and its end-point offset from the
goal the hand stopped at (nearest within the settings' radius; no goal in reach, no lesson). The true labels are used only
to score. The same reaches are also scored without adaptation, so the table shows what adapting
bought on exactly those reaches.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from intentd.daemon.model.adaptation import AdaptationSettings, TimeScale, teach_reach
from intentd.daemon.model.served import served_model
from intentd.protocol.dataset import Dataset, Episode
from intentd.tools import metrics

#: Rows of the report: reaches seen before the scored one, [low, high) bins (the issue's 1, 2, 5, 10, 20).
SEEN_BINS = ((0, 1), (1, 2), (2, 5), (5, 10), (10, 20), (20, None))


@dataclass
class PrequentialRecord:
    """One scored reach."""

    subject: str
    episode: str
    seen: int  # reaches this person had taught before this one
    time_scale: float  # the factor it was predicted with
    goal_spread: float  # the goal spread (m) it was predicted with (the model's until offsets widen it)
    credit: np.ndarray  # (F,) MAP correctness credit at each fraction, adapted
    credit_static: np.ndarray  # (F,) the same without adaptation
    p_true: np.ndarray  # (F,) probability of the true goal, adapted


def warped(episode: Episode, scale: TimeScale) -> Episode:
    """The episode on the person's clock (``TimeScale.warp`` from its first hand sample)."""
    t0 = float(episode.t[0])
    gaze_t = None if episode.gaze_t is None else scale.warp(np.asarray(episode.gaze_t, dtype=float), t0)
    return Episode(episode.episode, episode.goal_set, episode.goal, scale.warp(np.asarray(episode.t, dtype=float), t0),
                   episode.hand, subject=episode.subject, split=episode.split, gaze_t=gaze_t, gaze=episode.gaze,
                   ended=episode.ended)


def prequential(model, dataset: Dataset, episodes: list[Episode], fractions,
                settings: AdaptationSettings = AdaptationSettings()) -> list[PrequentialRecord]:
    """Per subject, its episodes by start time: predict each on the person's clock learnt so far,
    then teach it. ``model`` needs ``predict_proba`` and ``expected_duration`` (inverse LQR)."""
    fractions = np.asarray(fractions, dtype=float)
    by_subject: dict[str, list[Episode]] = {}
    for e in episodes:
        by_subject.setdefault(e.subject, []).append(e)
    records = []
    reference = served_model(model).end_offset_reference  # None: the offset is not learnt
    for subject, own in by_subject.items():
        scale = TimeScale(settings)
        for e in sorted(own, key=lambda e: float(e.t[0])):
            e = e.whole()  # a whole reach: its end is known, as evaluate.score_method scores it
            goals = dataset.goals_of(e)
            true = goals.index(e.goal)
            rows = metrics.fraction_rows(e.t, fractions)
            # where this person stops (the runtime's set_goal_spread and set_goal_offsets)
            served, read_goals, spread = model, goals, model.evidence.goal_spread
            if reference is not None:
                spread = scale.goal_spread(*reference)
                if spread != reference[0]:
                    served = model.with_settings(evidence=replace(model.evidence, goal_spread=spread))
                offsets = scale.goal_offsets_for(goals.name, goals.ids)
                if offsets is not None:
                    read_goals = replace(goals, positions=goals.positions + offsets)
            adapted = served.predict_proba(warped(e, scale), read_goals)[rows]
            same = scale.factor == 1.0 and served is model and read_goals is goals
            static = adapted if same else model.predict_proba(e, goals)[rows]
            y = np.full(len(rows), true)
            records.append(PrequentialRecord(
                subject, e.episode, scale.reaches, scale.factor, float(spread),
                metrics.correct_credit(adapted, y), metrics.correct_credit(static, y), adapted[:, true],
            ))
            teach_reach(scale, model, e.t[0], e.t[-1], e.hand[0], e.hand[-1], goals.positions, goals.name, goals.ids)
    return records


def summary(records: list[PrequentialRecord], fractions) -> list[dict]:
    """Per ``SEEN_BINS`` row: reaches, accuracy adapted and static at each fraction, mean factor."""
    rows = []
    for lo, hi in SEEN_BINS:
        chosen = [r for r in records if r.seen >= lo and (hi is None or r.seen < hi)]
        if not chosen:
            continue
        rows.append({
            "seen": [lo, hi],
            "reaches": len(chosen),
            "accuracy": np.mean([r.credit for r in chosen], axis=0).tolist(),
            "accuracy_static": np.mean([r.credit_static for r in chosen], axis=0).tolist(),
            "time_scale_median": float(np.median([r.time_scale for r in chosen])),
            "goal_spread_median_m": float(np.median([r.goal_spread for r in chosen])),
        })
    return rows


def summary_by_subject(records: list[PrequentialRecord], fractions) -> dict[str, list[dict]]:
    """:func:`summary` per test person (a pooled table hides which person adapting helped)."""
    subjects = sorted({r.subject for r in records})
    return {s: summary([r for r in records if r.subject == s], fractions) for s in subjects}


def markdown(name: str, rows: list[dict], fractions, at: float = 0.4) -> list[str]:
    """The report's table for one method: accuracy at ``at`` against reaches seen."""
    f = int(np.argmin(np.abs(np.asarray(fractions) - at)))
    lines = [f"| Reaches seen | Reaches | {name} adapted, {round(100 * fractions[f])}% | without adaptation | "
             "median time scale | median goal spread (cm) |", "|---|---|---|---|---|---|"]
    for r in rows:
        lo, hi = r["seen"]
        label = f"{lo}" if hi == lo + 1 else (f"{lo}-{hi - 1}" if hi is not None else f"{lo}+")
        lines.append(f"| {label} | {r['reaches']} | {100 * r['accuracy'][f]:.1f} | {100 * r['accuracy_static'][f]:.1f} | "
                     f"{r['time_scale_median']:.2f} | {100 * r['goal_spread_median_m']:.2f} |")
    return lines
