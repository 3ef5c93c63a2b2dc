"""Figures of the circle test and of twin runs, with matplotlib (optional: `pip install cdpr-printer[plot]`).

    circle_errors(runs, path)     Figures 23 / 24 / 27: height and radial error (µm) against time
    circle_fft(run, path)         Figures 25 / 26: FFT amplitude of the x, y, z errors (µm) against frequency
    circle_figures(runs, dir)     both (and the comparison when there are several runs) -> [paths]
    path_errors(s_m, err_m, path, title)   error along a printed path (simulate)
    error_parts_in_time(time_s, err_m, path, marks_s, title)   3-D, horizontal, vertical error against time
    layer_errors(rows, path, title)        RMS and max per layer, bars (simulate's layer rows)
    winding_figures(fit, dir)     Figures 19 / 20: a winch's length error against its angle, with the layer
matplotlib is imported inside each function, with the Agg backend, so the package never needs it
unless a plot is asked for; without it `PlotError` says how to install it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cdpr_printer.errors import CdprError


class PlotError(CdprError):
    """Plotting is not possible (matplotlib missing, or the output directory cannot be written)."""


def _pyplot():
    try:
        import matplotlib
    except ImportError:
        raise PlotError("plots need matplotlib: pip install matplotlib (or cdpr-printer[plot])") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def error_spectrum(time_s: np.ndarray, err: np.ndarray):
    """One-sided amplitude spectrum of err (K,) or (K, m) sampled uniformly: (freq_hz (F,), amp (F, ...)).

    The mean is removed first; amplitude = 2 |X_k| / K (the amplitude of a sinusoid at f_k)."""
    e = np.asarray(err, dtype=float)
    e = e - e.mean(axis=0)
    dt = float(np.median(np.diff(time_s)))
    k = e.shape[0]
    spec = np.fft.rfft(e, axis=0)
    amp = 2.0 * np.abs(spec) / k
    return np.fft.rfftfreq(k, dt), amp


def circle_errors(runs, path, title: str | None = None) -> Path:
    """Height (top) and radial (bottom) error of point 1 in µm against time, one line per run."""
    plt = _pyplot()
    fig, (ax_h, ax_r) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for r in runs:
        ax_h.plot(r.time_s, r.height_m * 1e6, lw=0.9, label=r.spec.label)
        ax_r.plot(r.time_s, r.radial_m * 1e6, lw=0.9, label=r.spec.label)
    ax_h.set_ylabel("height error (µm)")
    ax_r.set_ylabel("radial error (µm)")
    ax_r.set_xlabel("time (s)")
    for ax in (ax_h, ax_r):
        ax.grid(True, alpha=0.3)
        ax.axvline(runs[0].spec.duration_s, color="k", lw=0.5, ls=":")
    ax_h.legend(fontsize=8)
    fig.suptitle(title or "Circle test: height and radial error of point 1 (cf. Figures 23, 24, 27)")
    return _save(fig, plt, path)


def circle_fft(run, path, f_max_hz: float = 50.0) -> Path:
    """Amplitude of the Fourier transform of the x, y, z errors over the circle (cf. Figures 25, 26)."""
    plt = _pyplot()
    m = run.on_circle
    freq, amp = error_spectrum(run.time_s[m], (run.measured_m[m] - run.desired_m[m]) * 1e6)
    keep = (freq > 0) & (freq <= f_max_hz)
    fig, axes = plt.subplots(3, 1, figsize=(8, 6), sharex=True)
    for j, (ax, name) in enumerate(zip(axes, "xyz", strict=True)):
        # log amplitude: the 13–18 Hz peaks are 2–3 decades below the path's own low-frequency error
        a = amp[keep, j]
        ax.semilogy(freq[keep], np.maximum(a, 1e-6), lw=0.9)
        top = float(a.max()) if a.size else 1.0
        ax.set_ylim(max(top * 1e-5, 1e-6), top * 2 if top > 0 else 1.0)
        ax.set_ylabel(f"{name} (µm)")
        ax.grid(True, which="both", alpha=0.3)
    axes[-1].set_xlabel("frequency (Hz)")
    fig.suptitle(f"FFT amplitude of the errors at point 1, {run.spec.label} (cf. Figures 25, 26)")
    return _save(fig, plt, path)


def circle_figures(runs, directory) -> list[Path]:
    """The figures of a circle-test invocation in `directory`: errors and FFT per run, and, with more than
    one run, the comparison (Figure 27). Returns the paths written."""
    d = _plot_dir(directory)
    out = []
    for r in runs:
        s = r.spec
        comp = "dynamic" if s.dynamic else ("elastic" if s.elastic else "rigid")
        stem = f"circle_{s.platform}_l{s.preload}_{comp}" + (f"_mismatch{s.mismatch.seed}" if s.mismatch else "")
        out.append(circle_errors([r], d / f"{stem}_errors.png"))
        out.append(circle_fft(r, d / f"{stem}_fft.png"))
    if len(runs) > 1:
        out.append(circle_errors(runs, d / "circle_comparison.png",
                                 title="Height and radial error with and without elastic compensation "
                                       "(cf. Figure 27)"))
    return out


def path_errors(s_m: np.ndarray, err_m: np.ndarray, path, title: str = "Path error") -> Path:
    """Distance to the commanded path (µm) against the arc length travelled (m)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.plot(s_m, np.asarray(err_m) * 1e6, lw=0.8)
    ax.set_xlabel("path length (m)")
    ax.set_ylabel("error (µm)")
    ax.grid(True, alpha=0.3)
    ax.set_title(title)
    return _save(fig, plt, path)


def error_parts_in_time(time_s: np.ndarray, err_m: np.ndarray, path, marks_s=(),
                        title: str = "Error against time") -> Path:
    """The 3-D norm, horizontal (xy) norm and vertical part of err_m (K, 3) in µm against time_s (K,), one
    panel each; a dotted line at each of marks_s (s), e.g. the layer changes."""
    plt = _pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(9, 6.5), sharex=True)
    e = np.asarray(err_m, dtype=float) * 1e6
    parts = (("3-D", np.linalg.norm(e, axis=1)), ("horizontal", np.hypot(e[:, 0], e[:, 1])), ("vertical", e[:, 2]))
    for ax, (name, v) in zip(axes, parts, strict=True):
        ax.plot(time_s, v, lw=0.6)
        ax.set_ylabel(f"{name} (µm)")
        ax.grid(True, alpha=0.3)
        for t in marks_s:
            ax.axvline(t, color="k", lw=0.4, ls=":")
    axes[-1].set_xlabel("print time (s)")
    fig.suptitle(title)
    return _save(fig, plt, path)


def layer_errors(rows: list[dict], path, title: str = "Error per layer") -> Path:
    """Bars of RMS and max (µm) per layer for the 3-D, horizontal and vertical error; rows as
    `SimulateRun.layers()` gives them (keys layer, error_{3d,horizontal,vertical}_{rms,max}_um)."""
    plt = _pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(9, 6.5), sharex=True)
    x = np.arange(len(rows))
    for ax, part in zip(axes, ("3d", "horizontal", "vertical"), strict=True):
        ax.bar(x - 0.2, [r[f"error_{part}_rms_um"] for r in rows], 0.4, label="RMS")
        ax.bar(x + 0.2, [r[f"error_{part}_max_um"] for r in rows], 0.4, label="max")
        ax.set_ylabel(f"{part} (µm)")
        ax.grid(True, axis="y", alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[-1].set_xticks(x, [str(r["layer"]) for r in rows], rotation=90, fontsize=7)
    axes[-1].set_xlabel("layer")
    fig.suptitle(title)
    return _save(fig, plt, path)


def winding_figures(fit, directory) -> list[Path]:
    """Figures 19 and 20 for one winch (a `calibration.WindingFit`) as PNGs in directory: the length error
    (mm) against the winch angle with the continuous radius of eq. 33 and with Algorithm 1's layers, the
    layer on a second axis. Returns the paths written."""
    plt = _pyplot()
    d = _plot_dir(directory)
    mm = 1e-3
    deg = np.degrees(fit.angle_rad)
    order = np.argsort(deg, kind="stable")
    paths = []
    for fig_no, res, title in ((19, fit.linear_residual_m, "continuous winding radius (eq. 33)"),
                               (20, fit.layer_residual_m, "winding radius variation (Algorithm 1)")):
        fig, ax = plt.subplots(figsize=(8, 4.5))
        ax.plot(deg[order], res[order] / mm, ".-", color="tab:blue", ms=3, lw=0.8, label="length error")
        ax.axhspan(-fit.resolution_m / mm, fit.resolution_m / mm, color="0.85", label="sensor resolution")
        ax.set_xlabel("winch angle (deg)")
        ax.set_ylabel("length error (mm)", color="tab:blue")
        ax2 = ax.twinx()
        ax2.step(deg[order], fit.layer[order], where="post", color="tab:red", lw=1.0)
        ax2.set_ylabel("layer", color="tab:red")
        ax.set_title(f"cable {fit.cable + 1}: length error with {title}")
        ax.legend(loc="upper left")
        paths.append(_save(fig, plt, d / f"winding_cable{fit.cable + 1}_fig{fig_no}.png"))
    return paths


def _plot_dir(directory) -> Path:
    d = Path(directory)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise PlotError(f"{d}: cannot create the plot directory: {e.strerror}") from None
    return d


def _save(fig, plt, path) -> Path:
    p = Path(path)
    try:
        fig.tight_layout()
        fig.savefig(p, dpi=120)
    except OSError as e:
        raise PlotError(f"{p}: cannot write the figure: {e.strerror}") from None
    finally:
        plt.close(fig)
    return p
