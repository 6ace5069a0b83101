"""PNG plots of an estimation run (matplotlib, an optional dependency).

``pip install ".[plot]"`` brings matplotlib; without it :func:`plot_estimates` raises
a one-line :class:`~companion.errors.UserError` saying so.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from companion.errors import UserError


def require_matplotlib() -> None:
    """Raise the one-line :class:`UserError` now if matplotlib is missing."""
    _pyplot()


def _pyplot():
    try:
        import matplotlib
    except ImportError as exc:
        raise UserError("plots need matplotlib: pip install 'acoustic-wall-companion[plot]'"
                        ) from exc
    import logging

    matplotlib.use("Agg")   # files only: no display on a companion board
    logging.getLogger("matplotlib").setLevel(logging.WARNING)
    import matplotlib.pyplot as plt
    return plt


def plot_estimates(path, estimates, *, title: str = "", spectra=None, truth_m=None) -> None:
    """Write a PNG: distance and quality over time, and the last window's analysis.

    Parameters
    ----------
    path : str or Path
        PNG to write.
    estimates : sequence of Estimate
    title : str
    spectra : tuple (freqs_hz, diff_db, delays_distance_m, z, threshold_z), optional
        The last update's dB difference (shape (M,)) over ``freqs_hz`` and its ripple
        power ``z`` over the wall distance of each quefrency cell.
    truth_m : float or callable of t_s, optional
        True distance, drawn for comparison (simulations).
    """
    plt = _pyplot()
    n_rows = 3 if spectra is not None else 2
    fig, axes = plt.subplots(n_rows, 1, figsize=(9, 2.6 * n_rows + 0.6), constrained_layout=True)
    t = np.array([e.t_s for e in estimates])
    d = np.array([np.nan if e.distance_m is None else e.distance_m for e in estimates])
    q = np.array([e.quality for e in estimates])
    ax = axes[0]
    ok = np.isfinite(d)
    sc = ax.scatter(t[ok], d[ok], c=q[ok], s=6, cmap="viridis", vmin=0, vmax=100,
                    label="estimate")
    if truth_m is not None:
        tt = np.linspace(t.min() if t.size else 0, t.max() if t.size else 1, 500)
        truth = truth_m(tt) if callable(truth_m) else np.full_like(tt, truth_m)
        ax.plot(tt, truth, "k--", lw=1, label="truth")
    if (~ok).any():
        # A rug along the bottom edge, not at distance 0: there is no distance there.
        ax.plot(t[~ok], np.full((~ok).sum(), 0.03), "|", color="tab:red", ms=6,
                transform=ax.get_xaxis_transform(), label="no confident estimate")
    ax.set_ylabel("distance, m")
    ax.set_xlabel("time, s")
    ax.legend(loc="upper right", fontsize=8)
    fig.colorbar(sc, ax=ax, label="quality")
    ax.set_title(title or f"{ok.sum()} of {t.size} updates with a distance")
    ax = axes[1]
    ax.plot(t, q, lw=0.8)
    ax.set_ylim(-3, 103)
    ax.set_ylabel("quality")
    ax.set_xlabel("time, s")
    if spectra is not None:
        freqs_hz, diff_db, dist_m, z, thr = spectra
        ax = axes[2]
        ax.plot(dist_m, z, lw=0.8, label="ripple power z")
        ax.axhline(thr, color="tab:red", ls="--", lw=1, label="detection threshold")
        ax.set_xlabel("wall distance of the quefrency, m")
        ax.set_ylabel("z (last update)")
        ax.legend(loc="upper right", fontsize=8)
        inset = ax.inset_axes([0.45, 0.45, 0.3, 0.5])
        inset.plot(freqs_hz / 1000, diff_db, lw=0.5)
        inset.set_title("dB difference", fontsize=7)
        inset.set_xlabel("kHz", fontsize=7)
        inset.tick_params(labelsize=6)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def last_analysis(estimator):
    """``spectra`` for :func:`plot_estimates` from a default-method estimator, or None."""
    spectra = getattr(estimator, "spectra", None)
    if spectra is None or not estimator.window_full:
        return None
    meas_db, ref_db, valid = spectra()
    an = estimator.analyser
    diff = meas_db - ref_db
    z = an.analyse(diff, valid)
    cells = an.j_min + np.arange(z.size)
    dist = an.distance_of_delay(cells * an.dq_s)
    return an.freqs_hz, diff, dist, z, estimator.threshold_z


#: Event kinds of a closed-loop run drawn as vertical lines, and their colours.
_EVENT_COLOURS = {"action": "tab:blue", "mode_seen": "tab:purple", "refused": "tab:red",
                  "gave up": "tab:red"}


def plot_closed_loop(path, t_s, true_m, estimate_m, set_m, command_m_s, throttle, events, *,
                     spans=(), title: str = "", true_height_m=None, floor_m=None) -> None:
    """Write a PNG of a closed-loop wall-hold run (``companion sim``).

    Parameters
    ----------
    path : str or Path
    t_s : ndarray, shape (n,)
        Time, s.
    true_m, estimate_m, set_m : ndarray, shape (n,)
        True distance, the companion's estimate and the set distance (NaN: none), m.
    command_m_s : ndarray, shape (n,)
        Commanded velocity toward the wall (NaN: no setpoint), m/s.
    throttle : ndarray, shape (n,)
        Collective throttle, 0-1 (NaN: unknown).
    events : list of (t_s, kind, detail)
        Ground-station actions, mode changes and the companion's status texts; the
        wall-hold transitions among them are drawn and labelled.
    spans : sequence of (t0_s, t1_s, label)
        Intervals to shade (a gust, a noise burst at the microphone).
    true_height_m, floor_m : ndarray, shape (n,), optional
        The microphone's true height above the floor and the companion's floor reading
        (downward DISTANCE_SENSOR; NaN: none), m: a fourth panel when either is given.
    """
    plt = _pyplot()
    floor_panel = true_height_m is not None or floor_m is not None
    ratios = [3, 1.4, 1] + ([1.6] if floor_panel else [])
    fig, axes = plt.subplots(len(ratios), 1, figsize=(11, 8.5 + (2.2 if floor_panel else 0.0)), sharex=True,
                             constrained_layout=True, gridspec_kw={"height_ratios": ratios})
    ax = axes[0]
    ax.plot(t_s, true_m, color="k", lw=1.2, label="true distance")
    ax.plot(t_s, estimate_m, ".", color="tab:orange", ms=2.5, label="estimate (ACW_DIST)")
    ax.plot(t_s, set_m, color="tab:green", ls="--", lw=1.2, label="set distance")
    ax.set_ylabel("distance to the wall, m")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    for t0, t1, label in spans:
        for a in axes:
            a.axvspan(t0, t1, color="tab:cyan", alpha=0.15, lw=0)
        ax.annotate(label, (0.5 * (t0 + t1), 0.02), xycoords=("data", "axes fraction"),
                    fontsize=7, ha="center", color="tab:blue")
    for ts, kind, detail in events:
        colour = _EVENT_COLOURS.get(kind)
        text = detail
        if kind == "statustext" and not detail.startswith("autopilot"):
            text = detail.removeprefix("ACW: ")
            # The wall-hold transitions; the sensor's own come and go too often to label.
            if not any(w in text for w in ("wall-hold", "braking", "stopped", "holding",
                                           "too close", "not followed")):
                continue
            colour = "tab:gray"
        if colour is None:
            continue
        for a in axes:
            a.axvline(ts, color=colour, lw=0.6, alpha=0.5)
        ax.annotate(text, (ts, 1.0), xycoords=("data", "axes fraction"), rotation=90,
                    fontsize=6, va="top", ha="right", color=colour)
    ax = axes[1]
    ax.plot(t_s, command_m_s, color="tab:red", lw=1, label="commanded velocity toward the wall")
    ax.axhline(0, color="k", lw=0.5)
    ax.set_ylabel("m/s")
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    ax = axes[2]
    ax.plot(t_s, throttle, color="tab:brown", lw=1)
    ax.set_ylabel("throttle")
    ax.grid(alpha=0.3)
    if floor_panel:
        ax = axes[3]
        if true_height_m is not None:
            ax.plot(t_s, true_height_m, color="k", lw=1.2, label="true height of the microphone")
        if floor_m is not None:
            floor = np.asarray(floor_m, dtype=float)
            n_read = int(np.count_nonzero(np.isfinite(floor)))
            ax.plot(t_s, floor, ".", color="tab:olive", ms=2.5,
                    label=f"floor estimate (ACW_FLOOR){'' if n_read else ': none'}")
        ax.set_ylabel("above the floor, m")
        ax.set_ylim(bottom=0.0)
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time (autopilot), s")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
