"""PNG plots of an evaluation: measures against the fraction of the reach, and one episode's
posterior over time per method (as in Gaurav Fig. 3a and 3b-c).

Figures are drawn with matplotlib's object interface on the Agg canvas (``Figure`` +
``FigureCanvasAgg``): no pyplot, no global state, no display needed.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import CSS4_COLORS
from matplotlib.figure import Figure

from intentd.protocol.dataset import Dataset

DPI = 110


def _save(fig: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=DPI, format="png")
    return path


def plot_measure(fractions, values: dict[str, list[float]], ylabel: str, path: Path, *, percent: bool = False,
                 curves: dict[str, tuple[np.ndarray, np.ndarray]] | None = None, title: str = "",
                 symlog: float = 0.0, bands: dict[str, tuple[list[float], list[float]]] | None = None) -> Path:
    """One line per method of a measure against the fraction of the reach (markers at the
    scored fractions; ``curves`` adds a fine line per method, e.g. the 1% accuracy curve).
    ``symlog`` > 0: a y axis linear below that value and logarithmic above, so that a hard
    predictor's 34.5-nat misses do not flatten everyone else's curve. ``bands`` shades each
    method's (low, high) interval at the scored fractions (the 95% interval over folds)."""
    fig = Figure(figsize=(6.4, 4.0))
    ax = fig.add_subplot()
    scale = 100.0 if percent else 1.0
    markers = "osD^v<>PX*"
    for i, (name, ys) in enumerate(values.items()):
        # ten colours, then a second marker: more than ten methods stay distinguishable
        colour, marker = f"C{i % 10}", markers[(i // 10) % len(markers)]
        ys = np.array([np.nan if v is None else v for v in ys], dtype=float) * scale
        if bands and name in bands:
            low, high = (np.array([np.nan if v is None else v for v in b], dtype=float) * scale for b in bands[name])
            ax.fill_between(100 * np.asarray(fractions), low, high, color=colour, alpha=0.12, lw=0)
        if curves and name in curves:
            xs, fine = curves[name]
            ax.plot(100 * np.asarray(xs), scale * np.asarray(fine), color=colour, lw=1.0, alpha=0.6,
                    ls="-" if i < 10 else "--")
            ax.plot(100 * np.asarray(fractions), ys, marker, color=colour, label=name)
        else:
            ax.plot(100 * np.asarray(fractions), ys, marker + ("-" if i < 10 else "--"), color=colour, label=name)
    if symlog > 0:
        ax.set_yscale("symlog", linthresh=symlog)
    ax.set_xlabel("fraction of the reach observed (%)")
    ax.set_ylabel(ylabel)
    ax.set_xlim(0, 100)
    if title:
        ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def plot_posteriors(t: np.ndarray, posteriors: dict[str, np.ndarray], goal_ids: tuple[str, ...], true_goal: str,
                    path: Path, title: str = "") -> Path:
    """One panel per method: P(g | s_1:t) of every goal against time, the true goal drawn thick."""
    n = len(posteriors)
    cols = 1 if n < 3 else 2
    rows = math.ceil(n / cols)
    fig = Figure(figsize=(6.0 * cols, 2.4 * rows + 0.6))
    seconds = np.asarray(t) - t[0]
    # goals named after colours (Mitra's bowls: yellow, black, red, green) are drawn in them
    named = all(g.lower() in CSS4_COLORS for g in goal_ids) and len({g.lower() for g in goal_ids}) == len(goal_ids)
    readable = {"yellow": "goldenrod", "white": "silver"}  # pale colours vanish on white paper
    colours = [readable.get(g.lower(), g.lower()) for g in goal_ids] if named else [f"C{j % 10}" for j in range(len(goal_ids))]
    for k, (name, proba) in enumerate(posteriors.items()):
        ax = fig.add_subplot(rows, cols, k + 1)
        for j, goal in enumerate(goal_ids):
            thick = goal == true_goal
            ax.plot(seconds, proba[:, j], color=colours[j], lw=2.5 if thick else 1.0,
                    label=f"{goal} (true)" if thick else goal)
        ax.set_title(name, fontsize=9)
        ax.set_ylim(-0.02, 1.02)
        ax.set_ylabel("P(goal)")
        ax.grid(alpha=0.3)
        if k >= n - cols:
            ax.set_xlabel("time since reach onset (s)")
        if k == 0:
            ax.legend(fontsize=7, ncol=min(len(goal_ids), 5))
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plot_accuracy_panels(fractions, accuracy: dict[str, list[float]], path: Path, *,
                         curves: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
                         bands: dict[str, tuple[list[float], list[float]]] | None = None,
                         reference: str | None = None, title: str = "") -> Path:
    """Small multiples: one panel per method (its accuracy at the scored fractions, its fine curve,
    its 95% band), each with the ``reference`` method (the best baseline) in grey, so no legend
    covers data and no colour repeats."""
    names = list(accuracy)
    cols = min(4, len(names))
    rows = math.ceil(len(names) / cols)
    fig = Figure(figsize=(3.0 * cols, 2.4 * rows + 0.5))
    x = 100 * np.asarray(fractions)
    for k, name in enumerate(names):
        ax = fig.add_subplot(rows, cols, k + 1)
        if reference is not None and reference != name and reference in accuracy:
            ax.plot(x, 100 * np.asarray(accuracy[reference], dtype=float), "-", color="0.6", lw=1.2, label=reference)
        if bands and name in bands:
            low, high = (100 * np.array([np.nan if v is None else v for v in b], dtype=float) for b in bands[name])
            ax.fill_between(x, low, high, color="C0", alpha=0.2, lw=0)
        if curves and name in curves:
            xs, fine = curves[name]
            ax.plot(100 * np.asarray(xs), 100 * np.asarray(fine), color="C0", lw=0.8, alpha=0.6)
        ax.plot(x, 100 * np.array([np.nan if v is None else v for v in accuracy[name]], dtype=float), "o-", color="C0",
                ms=3)
        ax.set_title(name, fontsize=8)
        ax.set_ylim(0, 102)
        ax.set_xlim(0, 100)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
        if k % cols == 0:
            ax.set_ylabel("accuracy (%)", fontsize=8)
        if k >= len(names) - cols:
            ax.set_xlabel("reach observed (%)", fontsize=8)
        if reference is not None and reference != name and k == 0:
            ax.legend(fontsize=6, loc="lower right")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def plot_reliability(fractions, reliability: dict, ece: list[float], path: Path, title: str = "") -> Path:
    """A reliability diagram (Guo et al. 2017, Fig. 1): per scored fraction, the accuracy of the
    MAP goal against its confidence in equal-width bins (marker area ~ the bin's count); the
    diagonal is calibration, points below it are overconfidence. The legend gives each fraction's
    ECE over the plotted predictions and, when the reliability block has it, the ECE a calibrated
    predictor with the same confidences would score on as many (``metrics.calibrated_ece``)."""
    fig = Figure(figsize=(4.8, 4.6))
    ax = fig.add_subplot()
    ax.plot([0, 1], [0, 1], color="grey", lw=1, ls=":", label="calibrated")
    for i, f in enumerate(fractions):
        conf = np.asarray(reliability["confidence"][i], dtype=float)
        acc = np.asarray(reliability["accuracy"][i], dtype=float)
        count = np.asarray(reliability["count"][i], dtype=float)
        keep = count > 0
        if not keep.any():
            continue
        ax.plot(conf[keep], acc[keep], "-", color=f"C{i % 10}", lw=1, alpha=0.7)
        if "ece_calibrated" in reliability:  # the plotted (pooled) predictions' ECE and its reference
            label = (f"{round(100 * f)}% (ECE {reliability['ece'][i]:.3f}; "
                     f"if calibrated {reliability['ece_calibrated'][i]:.3f})")
        else:
            label = f"{round(100 * f)}% (ECE {ece[i]:.3f})" if ece[i] is not None else f"{round(100 * f)}%"
        ax.scatter(conf[keep], acc[keep], s=12 + 120 * count[keep] / count.sum(), color=f"C{i % 10}", label=label)
    ax.set_xlim(0, 1.02)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("confidence of the MAP goal")
    ax.set_ylabel("accuracy")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", title="observed", title_fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def plot_prequential(fractions, summaries: dict[str, list[dict]], path: Path, at: float = 0.4) -> Path:
    """Accuracy at fraction ``at`` against the reaches a person had taught before (the
    prequential rows), with adaptation (solid) and without it on the same reaches (dashed)."""
    f = int(np.argmin(np.abs(np.asarray(fractions) - at)))
    fig = Figure(figsize=(6.0, 3.8))
    ax = fig.add_subplot()
    for i, (name, rows) in enumerate(summaries.items()):
        labels = [f"{r['seen'][0]}" if r["seen"][1] == r["seen"][0] + 1 else
                  (f"{r['seen'][0]}-{r['seen'][1] - 1}" if r["seen"][1] is not None else f"{r['seen'][0]}+") for r in rows]
        x = np.arange(len(rows))
        ax.plot(x, [100 * r["accuracy"][f] for r in rows], "o-", color=f"C{i % 10}", label=f"{name}, adapted")
        ax.plot(x, [100 * r["accuracy_static"][f] for r in rows], "s--", color=f"C{i % 10}", alpha=0.6,
                label=f"{name}, as trained")
        ax.set_xticks(x, labels)
    ax.set_xlabel("reaches the person had completed before")
    ax.set_ylabel(f"accuracy at {round(100 * fractions[f])}% of the reach (%)")
    ax.set_ylim(0, 102)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Online adaptation, prequential (each reach predicted before it teaches)", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def write_all(result, test: Dataset, episode_id: str, directory: Path) -> dict[str, Path]:
    """The evaluation's plots into ``directory``; returns {title: path}."""
    directory = Path(directory)
    fractions = result.fractions
    from intentd.tools.evaluate import FINE_FRACTIONS

    written = {
        "Log loss against fraction": plot_measure(
            fractions, {n: s.measures["log_loss"] for n, s in result.scores.items()},
            "log loss of the true goal (nats)", directory / "log_loss.png",
            title="Log loss of the true goal (cf. Gaurav Fig. 3a)", symlog=0.1,
        ),
        "Accuracy against fraction": plot_measure(
            fractions, {n: s.measures["accuracy"] for n, s in result.scores.items()},
            "accuracy (%)", directory / "accuracy.png", percent=True,
            curves={n: (FINE_FRACTIONS, s.sensitivity) for n, s in result.scores.items()},
            title="Accuracy / sensitivity (lines: 1% grid)" + (", bands: 95% over folds" if result.folds else ""),
            bands=None if result.folds is None else {
                n: tuple(zip(*[(lo, hi) for _, lo, hi in result.folds.interval(n, "accuracy")])) for n in result.scores},
        ),
    }
    baselines = [n for n in ("logistic_regression", "direction", "markov", "nearest_goal") if n in result.scores]
    reference = max(baselines, key=lambda n: np.nansum(np.array(result.scores[n].measures["accuracy"], dtype=float)),
                    default=None)
    written["Accuracy per method (small multiples)"] = plot_accuracy_panels(
        fractions, {n: s.measures["accuracy"] for n, s in result.scores.items()}, directory / "accuracy_panels.png",
        curves={n: (FINE_FRACTIONS, s.sensitivity) for n, s in result.scores.items()},
        bands=None if result.folds is None else {
            n: tuple(zip(*[(lo, hi) for _, lo, hi in result.folds.interval(n, "accuracy")])) for n in result.scores},
        reference=reference, title=f"Accuracy per method; grey: the best baseline ({reference})" if reference else "")
    for name, scores in result.scores.items():
        if scores.confidence.size == 0:
            continue
        from intentd.tools.evaluate import reliability_json

        safe_name = "".join(c if c.isalnum() or c in "-_." else "_" for c in name)
        written[f"Reliability, {name}"] = plot_reliability(
            fractions, reliability_json(scores), scores.measures["ece"], directory / f"reliability_{safe_name}.png",
            title=f"{name}: reliability of the MAP goal",
        )
    adapted = {n: s.prequential for n, s in result.scores.items() if s.prequential is not None}
    if adapted:
        from intentd.tools.prequential import summary

        written["Online adaptation (prequential)"] = plot_prequential(
            fractions, {n: summary(r, fractions) for n, r in adapted.items()}, directory / "prequential.png")
    posteriors = {n: s.posteriors[episode_id] for n, s in result.scores.items() if episode_id in s.posteriors}
    if posteriors:
        episode = next(e for e in test.episodes if e.episode == episode_id)
        goals = test.goals_of(episode)
        safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in episode_id)
        written[f"Posterior over time, episode {episode_id}"] = plot_posteriors(
            episode.t, posteriors, goals.ids, episode.goal, directory / f"posterior_{safe}.png",
            title=f"episode {episode_id}, true goal {episode.goal} (cf. Gaurav Fig. 3b-c)",
        )
    return written
