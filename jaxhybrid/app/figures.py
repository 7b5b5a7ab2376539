"""Paper-style figures (Figs. 1-3 of Leite, Cruz & Lizarralde) from recorded time series.

numpy + matplotlib only (no jax), so it can run anywhere on saved ``.npz`` data.

``runs`` maps a run name ("paper", "classical", ...) to a dict of arrays with a
leading time axis (keys: t, p, p_d, e_p, xi, f_n, f_n_meas, e_q, u, v_h, v_o, v_f,
a_hat, k_hat_s, n_hat, n_true, sigma_min, in_contact). The FIRST run is the
reference case (single-run panels use it). Missing keys are skipped per panel;
non-finite samples are plotted as gaps (NaN), so a run that blew up does not
break the figure. Positions/errors are shown in mm, stiffness in N/mm.
"""
from __future__ import annotations

import functools
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from ..files import write_atomic  # noqa: E402

DPI = 200
ZOOM = (15.0, 30.0)  # steady-state window [s]
RUN_STYLES = ["-", "--", "-.", (0, (6, 1.5, 1, 1.5, 1, 1.5)), (0, (8, 2))]  # none is TRUE_STYLE's dots
XYZ = ["x", "y", "z"]

_RC = {"font.size": 9, "axes.titlesize": 9, "axes.labelsize": 9, "legend.fontsize": 7.5,
       "axes.grid": True, "grid.alpha": 0.3, "lines.linewidth": 1.1}


def styled(fn):
    """Apply the figure style locally (no global rcParams side effect)."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with plt.rc_context(_RC):
            return fn(*args, **kwargs)
    return wrapper


# ----------------------------------------------------------------------------- helpers
def _get(run, key):
    """Float array (non-finite -> NaN) truncated to len(t), or None if absent/empty."""
    if key not in run or run[key] is None:
        return None
    a = np.array(run[key], dtype=float, copy=True)
    if a.size == 0:
        return None
    a[~np.isfinite(a)] = np.nan
    t = run.get("t")
    if t is not None and key != "t":
        a = a[: len(t)]
    return a


def _t(run, key):
    """Time axis matched to series `key` (both truncated to the common length)."""
    t, a = _get(run, "t"), _get(run, key)
    if t is None or a is None:
        return None, None
    n = min(len(t), len(a))
    return t[:n], a[:n]


def _label(name):
    return name.replace("_", " ")


def _norm(a):
    return np.linalg.norm(a, axis=-1)  # NaN rows stay NaN


def _first(runs):
    if not runs:
        raise ValueError("runs is empty")
    return next(iter(runs.items()))


def contact_time(run):
    """First time with in_contact True (None if never / not recorded)."""
    t, c = _get(run, "t"), run.get("in_contact")
    if t is None or c is None:
        return None
    c = np.asarray(c, dtype=bool)[: len(t)]
    idx = np.flatnonzero(c)
    return float(t[idx[0]]) if idx.size else None


def _zoom_window(runs):
    """[15, 30] s if the runs reach 15 s, else the second half of the longest run."""
    ends = [np.nanmax(t) for r in runs.values() if (t := _get(r, "t")) is not None and np.isfinite(t).any()]
    if not ends:
        return None
    t_end = max(ends)
    if t_end > ZOOM[0]:
        return ZOOM[0], min(ZOOM[1], t_end)
    return (0.5 * t_end, t_end) if t_end > 0 else None


CONTACT_STYLE = dict(color="k", ls=(0, (2, 2)), lw=0.8, alpha=0.7)  # the first-contact line


def _vline(ax, t_c):
    if t_c is not None and np.isfinite(t_c):
        ax.axvline(t_c, **CONTACT_STYLE)


def _marks(t_c, win=None) -> list:
    """Legend entries for the first-contact line and the shaded steady-state window."""
    from matplotlib.patches import Patch
    out = []
    if t_c is not None and np.isfinite(t_c):
        out.append(Line2D([], [], **CONTACT_STYLE, label=f"first contact, t = {t_c:.2f} s"))
    if win is not None:
        out.append(Patch(color="0.85", alpha=0.5, lw=0, label="steady state (zoomed at right)"))
    return out


def _clip_transient(ax, t, a, unit: str) -> str:
    """Limit the y axis to the signal after its start transient where a spike (the step start,
    the contact) would flatten it: the 0.5-99.5 % range of the samples (widened 15 %) when the
    peak is over 3x that range; returns the title's note of what was clipped ('' if nothing)."""
    v = a[np.isfinite(a)]
    if v.size < 10:
        return ""
    lo, hi = np.percentile(v, [0.5, 99.5])
    span = max(hi - lo, 1e-12)
    peak = float(np.max(np.abs(v)))
    if peak <= max(abs(lo), abs(hi)) + 3.0 * span:
        return ""
    ax.set_ylim(lo - 0.15 * span, hi + 0.15 * span)
    at = float(t[np.nanargmax(np.max(np.abs(np.nan_to_num(a)).reshape(len(a), -1), axis=1))])
    return f"; clipped: peak {peak:.3g} {unit} at t = {at:.2f} s"


def save(fig, out_dir, name):
    """Save and close a figure as ``out_dir/name`` (the one place figures are written); returns
    the path as a string. ``out_dir=None``: nothing is written, and the open Figure is returned
    (a result's ``plot()`` in a notebook)."""
    if out_dir is None:
        fig.set_label(os.path.splitext(name)[0])  # its file name's stem, to find it by
        return fig
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, name)
    fmt = os.path.splitext(name)[1].lstrip(".") or "png"
    try:  # atomic, as every file of a run folder: a cut run leaves the old figure or the new one
        write_atomic(Path(path), lambda fh: fig.savefig(fh, format=fmt, dpi=DPI, bbox_inches="tight"))
    finally:
        plt.close(fig)
    return path


def _overlay(ax, runs, fn, key, **kw):
    """Plot fn(series) vs t for every run that has `key`; first run drawn thickest and on top."""
    for i, (name, run) in enumerate(runs.items()):
        t, a = _t(run, key)
        if t is None:
            continue
        ax.plot(t, fn(a), color=f"C{i}", lw=1.5 if i == 0 else 1.0, zorder=3 if i == 0 else 2,
                alpha=1.0 if i == 0 else 0.85, label=_label(name), **kw)


def _components(ax, t, a, names, scale=1.0, colors=None):
    for j in range(a.shape[1]):
        ax.plot(t, scale * a[:, j], color=colors[j] if colors else f"C{j % 10}", label=names[j])


def _legend(ax, **kw):
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**kw)


# ----------------------------------------------------------------------------- Fig. 1
@styled
def fig_errors(runs, out_dir, f_d, t_contact=None):
    """Fig. 1: tangential position error, force error, orientation error (all runs) + steady-state zoom.
    The force error is against each run's recorded f_d(t) (the task's force profile), else ``f_d``."""
    runs = {k: ({**r, "force_err": np.asarray(r["f_n"]) - np.asarray(r.get("f_d", f_d))}
                if isinstance(r, dict) and "f_n" in r else r) for k, r in runs.items()}
    name0, run0 = _first(runs)
    win = _zoom_window(runs)
    rows = [
        ("(a) tangential position error", "xi", lambda a: 1e3 * _norm(a), r"$\|\xi\|$ [mm]"),
        ("(b) normal force error", "force_err", lambda a: a, r"$f_n - f_d$ [N]"),
        ("(c) orientation error", "e_q", lambda a: _norm(a[:, 1:]), r"$\|e_{qv}\|$ [-]"),
    ]
    fig, axd = plt.subplot_mosaic([["a", "az"], ["b", "bz"], ["c", "cz"], ["d", "d"]], figsize=(10, 10),
                                  layout="constrained", gridspec_kw={"width_ratios": [1.6, 1]})
    for (title, key, fn, ylab), r in zip(rows, "abc"):
        ax, az = axd[r], axd[r + "z"]
        _overlay(ax, runs, fn, key)
        _vline(ax, t_contact)
        ax.set(title=title, ylabel=ylab, xlabel="t [s]")
        if key == "force_err":
            ax.axhline(0.0, color="k", lw=0.6)
        if win is None:
            az.set_visible(False)
            continue
        ax.axvspan(*win, color="0.85", alpha=0.5, lw=0, zorder=0)
        for i, (name, run) in enumerate(runs.items()):
            t, a = _t(run, key)
            if t is None:
                continue
            m = (t >= win[0]) & (t <= win[1])
            az.plot(t[m], fn(a)[m], color=f"C{i}", lw=1.3 if i == 0 else 0.9, zorder=3 if i == 0 else 2)
        az.set(ylabel=ylab, xlabel="t [s]", xlim=win)
        az.set_title(rf"{title[4:]}: steady state, $t \in$ [{win[0]:.0f}, {win[1]:.0f}] s", loc="right")
    marks = _marks(t_contact, win)
    handles, _ = axd["a"].get_legend_handles_labels()
    if handles:
        axd["a"].legend(handles=handles + marks, loc="upper right")

    # (d) orientation error components, reference run
    ax = axd["d"]
    t, eq = _t(run0, "e_q")
    if t is not None:
        _components(ax, t, eq[:, 1:], [rf"$e_{{q{c}}}$" for c in XYZ])
        _vline(ax, t_contact)
        _legend(ax, loc="upper right", ncol=3)
    ax.set(title=f"(d) orientation error components ({_label(name0)})", ylabel=r"$e_{qv}$ [-]", xlabel="t [s]")
    return [save(fig, out_dir, "fig1_errors.png")]


# ----------------------------------------------------------------------------- Fig. 2
@styled
def fig_controls(runs, out_dir, t_contact=None):
    """Fig. 2: control signals of the first (paper) run: v_h, v_f, v_o and joint rates u."""
    name0, run0 = _first(runs)
    panels = [
        ("(a) hybrid translational velocity command", "v_h", 1e3, [rf"$v_{{h,{c}}}$" for c in XYZ], "[mm/s]"),
        ("(b) force velocity command", "v_f", 1e3, [r"$v_f$"], "[mm/s]"),
        ("(c) orientation command", "v_o", 1.0, [rf"$\omega_{{o,{c}}}$" for c in XYZ], "[rad/s]"),
        ("(d) joint velocity command", "u", 1.0, [rf"$u_{{{j}}}$" for j in range(1, 33)], "[rad/s]"),
    ]
    fig, axes = plt.subplots(len(panels), 1, figsize=(8, 9), sharex=True, layout="constrained")
    for ax, (title, key, scale, names, unit) in zip(axes, panels):
        t, a = _t(run0, key)
        note = ""
        if t is not None:
            a = a.reshape(len(a), -1)
            _components(ax, t, a, names[: a.shape[1]], scale)
            note = _clip_transient(ax, t, scale * a, unit.strip("[]"))
        _vline(ax, t_contact)
        handles, _ = ax.get_legend_handles_labels()
        if handles:
            ax.legend(handles=handles + _marks(t_contact), loc="upper left", bbox_to_anchor=(1.005, 1.0))
        sym = {"v_h": r"$v_h$", "v_f": r"$v_f$", "v_o": r"$\omega_o$", "u": r"$u$"}[key]
        ax.set(title=f"{title} ({_label(name0)}){note}", ylabel=f"{sym} {unit}")
    axes[-1].set_xlabel("t [s]")
    return [save(fig, out_dir, "fig2_controls.png")]


# ----------------------------------------------------------------------------- Fig. 3
def _cyl_parts(cylinder):
    if hasattr(cylinder, "center"):
        c, a, r = cylinder.center, cylinder.axis, cylinder.radius
    else:
        c, a, r = cylinder
    a = np.asarray(a, float)
    return np.asarray(c, float), a / np.linalg.norm(a), float(np.asarray(r))


def _draw_cylinder(ax, cylinder, pts):
    """Translucent cylinder patch covering the (finite) trajectory points `pts` (N,3) [m], drawn in mm."""
    c, a, rad = _cyl_parts(cylinder)
    pts = pts[np.isfinite(pts).all(axis=1)] if pts is not None else np.zeros((0, 3))
    if len(pts) == 0:  # nothing finite to frame: show a patch around an arbitrary radial direction
        perp = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        pts = c[None] + rad * perp[None] / np.linalg.norm(perp)
    rel = pts - c
    s = rel @ a
    radial = rel - np.outer(s, a)
    e1 = radial.mean(0)
    e1 = e1 - (e1 @ a) * a
    e1 = e1 / np.linalg.norm(e1) if np.linalg.norm(e1) > 1e-12 else np.cross(a, [1.0, 0, 0])
    e2 = np.cross(a, e1)
    ang = np.arctan2(radial @ e2, radial @ e1)
    ds, da = max(np.ptp(s), 0.05), max(np.ptp(ang), 0.2)
    S, A = np.meshgrid(np.linspace(s.min() - 0.15 * ds, s.max() + 0.15 * ds, 30),
                       np.linspace(ang.min() - 0.15 * da, ang.max() + 0.15 * da, 30))
    P = c + S[..., None] * a + rad * (np.cos(A)[..., None] * e1 + np.sin(A)[..., None] * e2)
    ax.plot_surface(*(1e3 * P[..., k] for k in range(3)), color="tab:gray", alpha=0.25,
                    linewidth=0, antialiased=True, shade=True)
    ax.plot([], [], color="tab:gray", alpha=0.5, lw=6, label="cylinder surface")
    return P.reshape(-1, 3)


def _draw_patch(ax, P, label):
    ax.plot_surface(*(1e3 * P[..., k] for k in range(3)), color="tab:gray", alpha=0.25,
                    linewidth=0, antialiased=True, shade=True)
    ax.plot([], [], color="tab:gray", alpha=0.5, lw=6, label=label)
    return P.reshape(-1, 3)


def _draw_surface(ax, surface, pts):
    """The surface of its kind (cylinder, sphere, plane) as a translucent patch covering the
    trajectory points ``pts`` (N, 3) [m]; ``surface``: a Surface, or (center, axis, radius) for
    the cylinder."""
    kind = getattr(surface, "kind", "cylinder")
    if kind == "cylinder":
        return _draw_cylinder(ax, surface, pts)
    c = np.asarray(surface.center, float)
    pts = pts[np.isfinite(pts).all(axis=1)] if pts is not None and len(pts) else c[None] + 0.05
    if kind == "plane":
        n = np.asarray(surface.axis, float)
        e1 = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        u, v = (pts - c) @ e1, (pts - c) @ e2
        du, dv = max(np.ptp(u), 0.05), max(np.ptp(v), 0.05)
        U, V = np.meshgrid(np.linspace(u.min() - 0.15 * du, u.max() + 0.15 * du, 2),
                           np.linspace(v.min() - 0.15 * dv, v.max() + 0.15 * dv, 2))
        return _draw_patch(ax, c + U[..., None] * e1 + V[..., None] * e2, "plane surface")
    rad = float(np.asarray(surface.radius))
    d = pts - c
    m = d.mean(0) / max(np.linalg.norm(d.mean(0)), 1e-12)
    e1 = np.cross(m, [1.0, 0, 0] if abs(m[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(m, e1)
    a1, a2 = np.arctan2(d @ e1, d @ m), np.arctan2(d @ e2, d @ m)
    s1, s2 = max(np.ptp(a1), 0.2), max(np.ptp(a2), 0.2)
    A1, A2 = np.meshgrid(np.linspace(a1.min() - 0.15 * s1, a1.max() + 0.15 * s1, 30),
                         np.linspace(a2.min() - 0.15 * s2, a2.max() + 0.15 * s2, 30))
    D = m + np.tan(A1)[..., None] * e1 + np.tan(A2)[..., None] * e2
    return _draw_patch(ax, c + rad * D / np.linalg.norm(D, axis=-1, keepdims=True), "sphere surface")


def on_surface(surface, pts) -> np.ndarray:
    """The points ``pts`` (N, 3) [m] moved along the surface normal onto the surface (the closest
    point of a cylinder, sphere or plane; ``surface``: a Surface, or (center, axis, radius) for the
    cylinder). The desired path p_d may lie off the surface (the paper's lies 20 mm in front of it);
    along the normal the controller tracks force, not p_d, so what it tracks of p_d is its
    tangential part: p_d projected on the surface (Fig. 3, the video)."""
    P = np.asarray(pts, float)
    kind = getattr(surface, "kind", "cylinder")
    if kind == "cylinder":
        c, a, r = _cyl_parts(surface)
        q = P - c
        along = np.outer(q @ a, a)
        radial = q - along
        norm = np.linalg.norm(radial, axis=-1, keepdims=True)
        return c + along + r * radial / np.where(norm > 0, norm, 1.0)
    c = np.asarray(surface.center, float)
    if kind == "plane":
        n = np.asarray(surface.axis, float)
        n = n / np.linalg.norm(n)
        return P - np.outer((P - c) @ n, n)
    d = P - c
    norm = np.linalg.norm(d, axis=-1, keepdims=True)
    return c + float(np.asarray(surface.radius)) * d / np.where(norm > 0, norm, 1.0)


PD_LABEL = r"desired $p_d$ on the surface"  # the part of p_d the controller tracks (on_surface)
TRUE_STYLE = (0, (1, 1.5))  # a true value's line: densely dotted, a style no run uses (RUN_STYLES)


@styled
def fig_trajectory(runs, out_dir, links_true, k_s_true, cylinder=None, t_contact=None,
                   basis=((0.0, 1.0, 0.0), (0.0, 0.0, 1.0)), parameter_names=None):
    """Fig. 3: (a) the path in the task plane (t1, t2; the paper's y-z), (b) the 3-D path on the
    surface (``cylinder``: the true Surface of any kind), (c) kinematic-parameter and (d)
    stiffness estimates. One function for the four panels of one figure, drawn in order (their
    shared axes and legend are set as they are drawn): 87 lines."""
    name0, run0 = _first(runs)
    b1, b2 = np.asarray(basis[0], float), np.asarray(basis[1], float)
    paper_plane = np.array_equal(b1, [0, 1, 0]) and np.array_equal(b2, [0, 0, 1])
    lab1, lab2 = ("y", "z") if paper_plane else ("u", "v")  # u, v: along the task basis t1, t2
    fig = plt.figure(figsize=(11, 8.5), layout="constrained")
    gs = fig.add_gridspec(2, 2)

    # (a) Lissajous in the y-z plane, mm relative to the mean of p_d
    ax = fig.add_subplot(gs[0, 0])
    p, pd = _get(run0, "p"), _get(run0, "p_d")
    if pd is not None and cylinder is not None:
        pd = on_surface(cylinder, pd)  # the tangential part: along the normal the controller tracks force
    ref = np.nanmean(pd, axis=0) if pd is not None and np.isfinite(pd).any() else np.zeros(3)
    uv = lambda q: (1e3 * ((q - ref) @ b1), 1e3 * ((q - ref) @ b2))
    if p is not None:
        ax.plot(*uv(p), color="C0", lw=1.6, label=r"measured $p$")
        if np.isfinite(p[0]).all():
            ax.plot(*uv(p[:1]), "o", color="C0", ms=4, label="start")
    if pd is not None:  # on top, so it stays visible where tracking is tight
        ax.plot(*uv(pd), color="k", ls=(0, (4, 2)), lw=0.9, label=PD_LABEL if cylinder is not None else
                r"desired $p_d$")
    plane = "y-z plane" if paper_plane else "task plane $(t_1, t_2)$"
    ax.set(title=f"(a) reference tracking in the {plane} ({_label(name0)})",
           xlabel=rf"${lab1} - \bar {lab1}_d$ [mm]", ylabel=rf"${lab2} - \bar {lab2}_d$ [mm]")
    ax.set_aspect("equal", adjustable="datalim")
    _legend(ax, loc="upper right")

    # (b) 3-D path on the cylinder (mm, base frame)
    ax = fig.add_subplot(gs[0, 1], projection="3d")
    extent = []
    if p is not None:
        c = run0.get("in_contact")
        c = np.asarray(c, bool)[: len(p)] if c is not None else np.ones(len(p), bool)
        P = 1e3 * p
        Pf = np.where(c[:, None], P, np.nan)
        Pa = np.where(~c[:, None], P, np.nan)
        ax.plot(*Pa.T, color="0.5", lw=0.9, label="free motion")
        ax.plot(*Pf.T, color="C0", lw=1.2, label="in contact")
        extent.append(p)
    if pd is not None and cylinder is not None:
        ax.plot(*(1e3 * pd).T, color="k", ls=(0, (4, 2)), lw=0.8, label=PD_LABEL)
    if cylinder is not None:
        sel = p[np.asarray(run0.get("in_contact", np.ones(len(p))), bool)[: len(p)]] if p is not None else None
        extent.append(_draw_surface(ax, cylinder, sel if sel is not None and len(sel) else p))
    if extent:
        E = 1e3 * np.concatenate(extent)
        E = E[np.isfinite(E).all(axis=1)]
        if len(E):
            lo, hi = E.min(0), E.max(0)
            ax.set(xlim=(lo[0], hi[0] + 1e-6), ylim=(lo[1], hi[1] + 1e-6), zlim=(lo[2], hi[2] + 1e-6))
            ax.set_box_aspect(np.maximum(hi - lo, 0.35 * np.max(hi - lo) + 1e-9))
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_major_locator(MaxNLocator(4))
    ax.set(title=f"(b) end-effector path on the surface ({_label(name0)})",
           xlabel="x [mm]", ylabel="y [mm]", zlabel="z [mm]")
    ax.view_init(elev=18, azim=-145)  # from the robot side (-x) of the surface
    _legend(ax, loc="upper left")

    # (c) link-length estimates, (d) stiffness estimate: all runs, distinct line styles
    axc, axd = fig.add_subplot(gs[1, 0]), fig.add_subplot(gs[1, 1])
    run_handles = []
    for i, (name, run) in enumerate(runs.items()):
        ls = RUN_STYLES[i % len(RUN_STYLES)]
        t, a = _t(run, "a_hat")
        if t is not None:
            a = a.reshape(len(a), -1)
            for j in range(a.shape[1]):
                axc.plot(t, 1e3 * a[:, j], color=f"C{j % 10}", ls=ls, lw=1.3 if i == 0 else 1.0)
        t, k = _t(run, "k_hat_s")
        if t is not None:
            axd.plot(t, 1e-3 * k.reshape(-1), color="C3", ls=ls, lw=1.3 if i == 0 else 1.0)
        run_handles.append(Line2D([], [], color="k", ls=ls, label=_label(name)))
    lt = np.atleast_1d(np.asarray(links_true, float))
    for j, l in enumerate(lt):
        axc.axhline(1e3 * l, color=f"C{j % 10}", ls=TRUE_STYLE, lw=1.0, alpha=0.9)
    axd.axhline(1e-3 * float(k_s_true), color="k", ls=TRUE_STYLE, lw=1.0)
    for ax in (axc, axd):
        _vline(ax, t_contact)
        ax.set_xlabel("t [s]")
    names = parameter_names or [rf"$\hat l_{j + 1}$" for j in range(len(lt))]
    comp = [Line2D([], [], color=f"C{j % 10}", label=names[j]) for j in range(len(lt))]
    true = [Line2D([], [], color="0.3", ls=TRUE_STYLE, lw=1.0, label="true value")]
    axc.legend(handles=comp + true + run_handles, loc="best", ncol=2)
    axd.legend(handles=[Line2D([], [], color="C3", label=r"$\hat k_s$")] + true + run_handles, loc="best")
    axc.set(title="(c) kinematic-parameter estimates", ylabel=r"$\hat a_k$ [mm]")
    axd.set(title="(d) stiffness estimate", ylabel=r"$\hat k_s$ [N/mm]")
    return [save(fig, out_dir, "fig3_trajectory.png")]


# ----------------------------------------------------------------------------- Fig. 4 (cascade)
def has_cascade(runs) -> bool:
    """True when some run carries a non-zero Slotine–Li sigma (a dynamic plant)."""
    return any((a := _get(r, "sigma")) is not None and np.nanmax(np.abs(a), initial=0.0) > 0
               for r in runs.values())


@styled
def fig_cascade(runs, out_dir, t_contact=None):
    """Fig. 4 (§5, Theorem 2): |sigma| of every run (log scale) and the joint torques of the first."""
    name0, run0 = _first(runs)
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True, layout="constrained")
    _overlay(axes[0], runs, _norm, "sigma")
    axes[0].set_yscale("log")
    axes[0].set(title=r"(a) Slotine–Li virtual velocity error $\|\sigma\|$", ylabel=r"$\|\sigma\|$ [rad/s]")
    _legend(axes[0], loc="upper right")
    t, tau = _t(run0, "tau")
    if t is not None:
        _components(axes[1], t, tau, [rf"$\tau_{{{j}}}$" for j in range(1, 33)])
        _legend(axes[1], loc="upper left", bbox_to_anchor=(1.005, 1.0))
    axes[1].set(title=f"(b) joint torques ({_label(name0)})", ylabel=r"$\tau$ [N m]", xlabel="t [s]")
    for ax in axes:
        _vline(ax, t_contact)
    return [save(fig, out_dir, "fig4_cascade.png")]


# ----------------------------------------------------------------------------- all
def write_paper_figures(runs, out_dir, f_d, links_true, k_s_true, cylinder=None, t_contact=None,
                        basis=((0.0, 1.0, 0.0), (0.0, 0.0, 1.0)), parameter_names=None):
    """Write Figs. 1-3 into out_dir (and Fig. 4 for the cascade); t_contact defaults to the
    first run's first in-contact sample; ``basis``: the task plane's (t1, t2)."""
    if t_contact is None:
        t_contact = contact_time(_first(runs)[1])
    paths = (fig_errors(runs, out_dir, f_d, t_contact)
             + fig_controls(runs, out_dir, t_contact)
             + fig_trajectory(runs, out_dir, links_true, k_s_true, cylinder, t_contact, basis, parameter_names))
    if has_cascade(runs):
        paths += fig_cascade(runs, out_dir, t_contact)
    return paths
