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
