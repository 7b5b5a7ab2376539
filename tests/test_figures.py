"""Smoke tests for jaxhybrid.app.figures on synthetic, analytic time series."""
import types

import numpy as np
import pytest

from jaxhybrid.app import figures

PNG_SIG = b"\x89PNG\r\n\x1a\n"
LINKS = np.array([0.2794, 0.2286, 0.0923])
K_S = 1.0e4  # N/m
F_D = 10.0
P0 = np.array([0.45, 0.0, 0.30])
RADIUS, GAP = 0.25, 0.02
CYL = (P0 + [GAP + RADIUS, 0.0, 0.0], np.array([0.0, 1.0, 0.0]), RADIUS)


def make_run(T=300, t_end=30.0, scale=1.0):
    """Paper-like run: Lissajous p_d in y-z, p on the cylinder after contact at 5 s, decaying errors."""
    t = np.linspace(0.0, t_end, T)
    w, r = np.pi / 5, 0.1
    p_d = P0 + np.stack([0 * t, r * np.cos(2 * w * t) - r, r * np.sin(w * t)], 1)
    decay = np.exp(-t / 2.0)[:, None]
    p = p_d + scale * 0.01 * decay * np.stack([np.ones_like(t), np.sin(t), np.cos(t)], 1)
    c, _, rad = CYL
    dz = p[:, 2] - c[2]
    contact = t >= 5.0
    p[contact, 0] = c[0] - np.sqrt(rad ** 2 - dz[contact] ** 2)  # on the surface
    xi = (p_d - p) * [0, 1, 1]
    e_q = np.stack([np.ones_like(t), *(scale * 0.05 * np.exp(-t) * np.cos(k * t) for k in (1, 2, 3))], 1)
    f_n = np.where(contact, F_D + scale * 3 * np.exp(-(t - 5)) * np.cos(3 * t) + 0.3 * np.sin(2 * t), 0.0)
    u = 0.2 * np.sin(np.outer(t, np.arange(1, 7)) * 0.3)
    return dict(
        t=t, p=p, p_d=p_d, e_p=p_d - p, xi=xi, f_n=f_n, f_n_meas=f_n + 0.05 * np.sin(40 * t), e_q=e_q, u=u,
        v_h=np.gradient(p_d, t, axis=0) + 0.01 * decay, v_o=0.1 * e_q[:, 1:], v_f=0.004 * np.tanh(F_D - f_n),
        a_hat=LINKS * (1.2 - 0.2 * (1 - np.exp(-t / scale))[:, None]),
        k_hat_s=K_S * (0.5 + 0.5 * (1 - np.exp(-t / (2 * scale)))), n_hat=np.tile([1.0, 0, 0], (T, 1)),
        n_true=np.tile([1.0, 0, 0], (T, 1)), sigma_min=0.1 + 0 * t, in_contact=contact,
    )


def with_nans(run):
    """A run that went non-finite half way (NaN and inf), like a diverged simulation."""
    run = {k: (v.astype(float) if k not in ("t", "in_contact") else v.copy()) for k, v in run.items()}
    n = len(run["t"])
    for k, v in run.items():
        if k not in ("t", "in_contact"):
            v[n // 2:] = np.nan
            v[n // 2 - 3] = np.inf
    return run


def check_pngs(paths, n=3):
    assert len(paths) == n
    for path in paths:
        with open(path, "rb") as fh:
            data = fh.read()
        assert len(data) > 1000 and data[:8] == PNG_SIG, path


def test_write_paper_figures(tmp_path):
    runs = {"paper": make_run(), "classical": make_run(scale=2.0)}
    paths = figures.write_paper_figures(runs, tmp_path, F_D, LINKS, K_S, cylinder=CYL)
    check_pngs(paths)
    assert sorted(p.rsplit("/", 1)[-1] for p in paths) == ["fig1_errors.png", "fig2_controls.png",
                                                           "fig3_trajectory.png"]


def test_nan_run_does_not_raise(tmp_path):
    runs = {"paper": make_run(), "no_force_adaptation": with_nans(make_run(scale=3.0))}
    check_pngs(figures.write_paper_figures(runs, tmp_path, F_D, LINKS, K_S, cylinder=CYL, t_contact=5.0))


@pytest.mark.parametrize("case", ["nan_first", "all_nan", "short", "missing_keys"])
def test_edge_cases(tmp_path, case):
    if case == "nan_first":  # the single-run panels use a broken run
        runs = {"paper": with_nans(make_run()), "classical": make_run()}
    elif case == "all_nan":
        bad = make_run(T=50)
        bad = {k: (np.full(np.shape(v), np.nan) if k not in ("t", "in_contact") else v) for k, v in bad.items()}
        runs = {"paper": bad}
    elif case == "short":  # ends before the 15 s steady-state window
        runs = {"paper": make_run(T=7, t_end=3.0), "other": make_run(T=300)}
    else:
        run = make_run()
        for k in ("a_hat", "k_hat_s", "u", "e_q", "in_contact"):
            run.pop(k)
        runs = {"paper": run, "classical": make_run()}
    cyl = types.SimpleNamespace(center=CYL[0], axis=CYL[1], radius=CYL[2])
    check_pngs(figures.write_paper_figures(runs, tmp_path, F_D, LINKS, K_S, cylinder=cyl))


def test_contact_time():
    # the first sample at or after the 5-s contact: within one sample spacing 30 s / 299
    run = make_run()
    assert 5.0 <= figures.contact_time(run) < 5.0 + (run["t"][1] - run["t"][0])
    assert figures.contact_time({"t": np.arange(3.0)}) is None


def test_cascade_figure_only_for_dynamic_runs(tmp_path):
    """Fig. 4 (|sigma|, tau) is written when a run has a non-zero sigma, not for the kinematic
    scheme (sigma = 0 by construction)."""
    kin = make_run()
    kin["sigma"] = np.zeros((len(kin["t"]), 6))
    assert not figures.has_cascade({"paper": kin})
    dyn = dict(kin, sigma=0.01 * np.exp(-kin["t"])[:, None] * np.ones(6),
               tau=np.sin(np.outer(kin["t"], np.arange(1, 7))))
    assert figures.has_cascade({"paper": dyn, "other": kin})
    paths = figures.write_paper_figures({"paper": dyn}, tmp_path, F_D, LINKS, K_S, CYL)
    assert [p.split("/")[-1] for p in paths][-1] == "fig4_cascade.png"
    assert (tmp_path / "fig4_cascade.png").read_bytes()[:8] == PNG_SIG


def _lines(ax):
    return [ln for ln in ax.get_lines() if len(ln.get_xdata())]


def _legend_texts(ax):
    leg = ax.get_legend()
    return [t.get_text() for t in leg.get_texts()] if leg is not None else []


def test_the_paper_figures_say_what_they_show():
    """Figs. 1-3 by content (issue 35): the desired path drawn where the controller tracks it (p_d
    on the true cylinder, labelled so: the synthetic p_d lies GAP in front of it), every panel
    letter once, the contact line and the steady window in a legend, a start spike clipped and
    said, and the true values in a line style that no run uses."""
    run = make_run()
    run["v_h"] = run["v_h"].copy()
    run["v_h"][1] = [2.0, -2.0, 2.0]  # a 2000 mm/s start spike, as the paper's step start gives
    runs = {"paper": run, "classical": make_run(scale=1.5)}
    fig1, fig2, fig3 = figures.write_paper_figures(runs, None, F_D, LINKS, K_S, cylinder=CYL, t_contact=5.0)
    assert [f.get_label() for f in (fig1, fig2, fig3)] == ["fig1_errors", "fig2_controls", "fig3_trajectory"]

    letters = [ax.get_title()[:3] for f in (fig1, fig2, fig3) for ax in f.axes if ax.get_title().startswith("(")]
    for f in (fig1, fig2, fig3):
        own = [ax.get_title()[:3] for ax in f.axes if ax.get_title().startswith("(")]
        assert len(own) == len(set(own)), own  # no "(a)" twice
    assert letters
    ax_a = next(ax for ax in fig1.axes if ax.get_title().startswith("(a)"))
    texts = _legend_texts(ax_a)
    assert {"paper", "classical", "first contact, t = 5.00 s", "steady state (zoomed at right)"} <= set(texts)
    assert all(ax.get_ylabel() for ax in fig1.axes + fig2.axes)  # units on every panel
    assert all("[" in ax.get_ylabel() for ax in fig1.axes + fig2.axes)

    v_h = next(ax for ax in fig2.axes if ax.get_title().startswith("(a)"))
    assert "clipped: peak 2e+03 mm/s at t = " in v_h.get_title()
    lo, hi = v_h.get_ylim()
    assert hi < 1000.0 and lo > -1000.0  # the spike does not set the range
    steady = 1e3 * run["v_h"][50:]
    assert lo <= steady.min() and steady.max() <= hi  # the rest of the signal is inside it

    a = next(ax for ax in fig3.axes if ax.get_title().startswith("(a)"))
    (pd,) = [ln for ln in _lines(a) if ln.get_label() == figures.PD_LABEL]
    assert figures.PD_LABEL in _legend_texts(a)
    b3 = next(ax for ax in fig3.axes if ax.get_title().startswith("(b)"))
    (pd3,) = [ln for ln in b3.get_lines() if ln.get_label() == figures.PD_LABEL]
    x, y, z = (np.asarray(v, float) / 1e3 for v in pd3.get_data_3d())
    c, axis, r = CYL
    q = np.stack([x, y, z], 1) - c
    radial = np.linalg.norm(q - np.outer(q @ axis, axis), axis=1)
    np.testing.assert_allclose(radial, r, atol=1e-9)  # on the surface ...
    raw = run["p_d"] - c
    assert np.all(np.abs(np.linalg.norm(raw - np.outer(raw @ axis, axis), axis=1) - r) > 0.5 * GAP)  # p_d is not
    # (a): the projected path's excursion equals the measured path's in contact (to the decaying error)
    pa = np.stack(pd.get_data(), 1)
    assert np.ptp(pa[:, 1]) == pytest.approx(1e3 * np.ptp(figures.on_surface(CYL, run["p_d"]) @ [0, 0, 1]),
                                             rel=1e-9)

    c3 = next(ax for ax in fig3.axes if ax.get_title().startswith("(c)"))
    dashes = lambda ln: (ln.get_linestyle(), str(ln._unscaled_dash_pattern))  # the drawn dash pattern
    run_styles = {dashes(ln) for ln in _lines(c3) if len(ln.get_xdata()) > 2}
    level = lambda ln: len(ln.get_ydata()) == 2 and ln.get_ydata()[0] == ln.get_ydata()[1]
    true_lines = [ln for ln in c3.get_lines() if level(ln)]  # axhline: the true values
    assert len(run_styles) == 2 and len(true_lines) == len(LINKS)
    assert all(dashes(ln) not in run_styles for ln in true_lines)
    assert {"true value", "paper", "classical"} <= set(_legend_texts(c3))
    import matplotlib.pyplot as plt
    for f in (fig1, fig2, fig3):
        plt.close(f)


def test_on_surface_is_the_closest_point_of_each_kind():
    """figures.on_surface against the closed forms: a cylinder's, a sphere's and a plane's closest
    point (the distance to the surface is 0 after it, and the move is along the normal)."""
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(20, 3))
    c, axis, r = np.array([0.1, -0.2, 0.3]), np.array([0.0, 0.6, 0.8]), 0.4
    on = figures.on_surface((c, axis, r), pts)
    q = on - c
    np.testing.assert_allclose(np.linalg.norm(q - np.outer(q @ axis, axis), axis=1), r, atol=1e-12)
    np.testing.assert_allclose((on - pts) @ axis, 0.0, atol=1e-12)  # moved radially only
    sphere = types.SimpleNamespace(kind="sphere", center=c, axis=axis, radius=r)
    on = figures.on_surface(sphere, pts)
    np.testing.assert_allclose(np.linalg.norm(on - c, axis=1), r, atol=1e-12)
    np.testing.assert_allclose(np.cross(on - c, pts - c), 0.0, atol=1e-12)  # along the ray from the centre
    plane = types.SimpleNamespace(kind="plane", center=c, axis=axis, radius=r)
    on = figures.on_surface(plane, pts)
    np.testing.assert_allclose((on - c) @ axis, 0.0, atol=1e-12)
    np.testing.assert_allclose(np.cross(on - pts, axis), 0.0, atol=1e-12)
