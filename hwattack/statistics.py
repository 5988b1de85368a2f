"""Few-run statistics of a comparison, with rliable (Agarwal et al. 2021), not re-implemented.

The score is a defender's mean |deviation| per episode [m] under its worst case: for each training
run, the attack (scripted or of the best-response scan) that hurt it most. For one defender and
setting the scores form a (training seeds x episodes) matrix. The episodes are the same seeded ones
for every defender, so they play the role of rliable's tasks: the stratified bootstrap resamples
the training runs within each episode column, and the interval says how much another set of
training seeds could move the figure.

rliable assumes higher is better; a deviation is better lower, so it sees the negated scores and
the point estimates and intervals are turned back into metres here.
"""

from __future__ import annotations

import warnings
from contextlib import contextmanager
from pathlib import Path

import numpy as np

#: bootstrap resamples: rliable's default is 50,000, but its bootstrap runs one Python step per
#: resample (and one Mann-Whitney test per episode for the probability of improvement); 2,000 is
#: what rliable's own examples use for the probability of improvement and keeps a grid to minutes
BOOTSTRAP_REPS = 2_000
CONFIDENCE = 0.95
REFERENCE = "recurrent_ppo"
ROW_HEIGHT = 0.37  # [in] per defender in the interval plot (rliable's default)  # the probability of improvement is over this defender


@contextmanager
def _seeded(seed: int):
    """NumPy's global random state seeded for the block and restored after it. rliable's resampling
    draws from it (arch ignores the random_state that rliable passes on, with a FutureWarning that is
    not the user's concern), so this is what makes an interval the same on every call."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            yield
    finally:
        np.random.set_state(state)


def interval_estimates(scores: dict[str, np.ndarray], reps: int = BOOTSTRAP_REPS, seed: int = 0) -> dict[str, dict]:
    """Per defender: IQM and median of its (runs x episodes) scores with 95 % stratified bootstrap
    CIs, as {"iqm": (point, low, high), "median": (...)} in metres."""
    from rliable import library as rly
    from rliable import metrics

    def aggregate(x):
        return np.array([metrics.aggregate_iqm(x), metrics.aggregate_median(x)])

    negated = {name: -np.asarray(v, dtype=float) for name, v in scores.items()}
    with _seeded(seed):
        points, intervals = rly.get_interval_estimates(negated, aggregate, reps=reps, confidence_interval_size=CONFIDENCE)
    out = {}
    for name in scores:
        p, ci = -points[name], -intervals[name]  # negation swaps the bounds
        out[name] = {metric: (float(p[i]), float(ci[1, i]), float(ci[0, i])) for i, metric in enumerate(("iqm", "median"))}
    return out


def probability_of_improvement(scores: dict[str, np.ndarray], reference: str = REFERENCE) -> dict[str, float]:
    """Per defender other than ``reference``: P(its score is lower than the reference's), averaged over
    episodes (rliable's Mann-Whitney form). A point estimate: rliable's bootstrap of it runs one
    Mann-Whitney test per episode per resample (about 30 ms a resample here), too slow for a grid.
    Empty when the reference is absent."""
    from rliable import metrics

    if reference not in scores:
        return {}
    ref = -np.asarray(scores[reference], dtype=float)
    return {name: float(metrics.probability_of_improvement(-np.asarray(v, dtype=float), ref))
            for name, v in scores.items() if name != reference and np.shape(v)[1] == ref.shape[1]}


def plot_interval_estimates(estimates: dict[str, dict], path: Path, title: str) -> Path:
    """IQM and median with their CIs, one row per defender (rliable's plot)."""
    from rliable import plot_utils

    from hwattack.runs import atomic_savefig

    names = list(estimates)
    points = {n: np.array([estimates[n]["iqm"][0], estimates[n]["median"][0]]) for n in names}
    intervals = {n: np.array([[estimates[n]["iqm"][1], estimates[n]["median"][1]],
                              [estimates[n]["iqm"][2], estimates[n]["median"][2]]]) for n in names}
    fig, _ = plot_utils.plot_interval_estimates(points, intervals, metric_names=["IQM", "Median"], algorithms=names,
                                                xlabel="mean |deviation| under the worst case (m)",
                                                row_height=ROW_HEIGHT, xlabel_y_coordinate=-0.5 / (ROW_HEIGHT * len(names)))
    fig.suptitle(title, fontsize=14, y=1 + 0.4 / (ROW_HEIGHT * len(names)))  # in figure fractions, above the metric titles
    try:
        return atomic_savefig(fig, path, bbox_inches="tight")  # rliable's figure puts its labels outside the axes
    finally:
        import matplotlib.pyplot as plt

        plt.close(fig)


def plot_performance_profile(scores: dict[str, np.ndarray], path: Path, title: str, reps: int = BOOTSTRAP_REPS,
                             seed: int = 0) -> Path:
    """The fraction of (run, episode) scores at or below each deviation tau, with bootstrap bands."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from rliable import library as rly
    from rliable import plot_utils

    from hwattack.runs import atomic_savefig

    values = np.concatenate([np.ravel(v) for v in scores.values()])
    taus = np.geomspace(max(values.min(), 1e-3) * 0.8, values.max() * 1.25, 81)
    # rliable counts scores above tau: on negated scores and thresholds that is "deviation <= tau"
    negated = {name: -np.asarray(v, dtype=float) for name, v in scores.items()}
    with _seeded(seed):
        profiles, cis = rly.create_performance_profile(negated, -taus, reps=reps)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    plot_utils.plot_performance_profiles(profiles, taus, performance_profile_cis=cis, colors=None,
                                         xlabel=r"mean |deviation| under the worst case $\tau$ (m)",
                                         ylabel=r"fraction of runs x episodes with deviation $\leq \tau$",
                                         labelsize="medium", ticklabelsize="small", ax=ax)
    ax.set_xscale("log")
    from matplotlib.ticker import NullFormatter, ScalarFormatter

    ax.xaxis.set_major_formatter(ScalarFormatter())
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.legend(ax.get_lines(), list(scores), fontsize=8, loc="lower right")
    ax.set_title(title, fontsize=11)
    fig.tight_layout()
    try:
        return atomic_savefig(fig, path)
    finally:
        plt.close(fig)
