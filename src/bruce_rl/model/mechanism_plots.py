r"""Diagnostic plots of the leg's parallel mechanisms (paper §III, eqs. 1-8).

:func:`write_plots` renders three PNGs from a :class:`~bruce_rl.model.builder.LegKinematics`:

* ``four_bar.png`` -- the ankle four-bar over its motor range: exact output angle against the
  degree-4 polynomial of eqs. (6)-(8), the velocity ratio ``ρ_4`` of eq. (5) against the ratio the
  polynomial implies (``1 / p'(q)``), the polynomial's error, and the singularity measure;
* ``five_bar.png`` -- the knee/ankle five-bar (eqs. 2-4) drawn in the thigh plane at a few poses
  (both assembly branches for the nominal one), its workspace over the (knee, ankle) box, and heat
  maps of the singularity measure and of ``det J`` over that box;
* ``differential.png`` -- the hip differential of eq. (1): a grid of motor angles mapped to
  (roll, pitch) for equal and unequal gear ratios, with each Jacobian.

Matplotlib is imported lazily (with the non-interactive ``Agg`` backend) so that importing this
module costs nothing and works without a display.
"""

from __future__ import annotations

import pathlib
from typing import TYPE_CHECKING

import numpy as np

from bruce_rl.files import UserError
from bruce_rl.mechanisms import differential, planar

if TYPE_CHECKING:  # pragma: no cover
    from bruce_rl.model.builder import LegKinematics

DPI = 120
_N_CURVE = 241   # samples along the four-bar's motor range
_N_GRID = 41     # samples per axis of the five-bar's (knee, ankle) box


def write_plots(kin: LegKinematics, out_dir: str | pathlib.Path) -> list[pathlib.Path]:
    """Write ``four_bar.png``, ``five_bar.png`` and ``differential.png`` into ``out_dir``.

    ``out_dir`` is created (with parents) if missing; a path that exists and is not a directory
    raises :class:`ValueError`. Returns the paths written, in that order.
    """
    out = pathlib.Path(out_dir)
    if out.exists() and not out.is_dir():
        raise UserError(f"write_plots: out_dir {str(out)!r} exists and is not a directory; "
                        f"pass a directory path (it is created if missing)")
    out.mkdir(parents=True, exist_ok=True)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for name, draw in (("four_bar.png", _four_bar_figure), ("five_bar.png", _five_bar_figure),
                       ("differential.png", _differential_figure)):
        fig = draw(plt, kin)
        path = out / name
        try:
            fig.savefig(path, dpi=DPI)
        finally:
            plt.close(fig)
        paths.append(path)
    return paths


# ---------------------------------------------------------------------- four-bar (eqs. 5-8)
def _four_bar_figure(plt, kin: LegKinematics):
    fourb = kin.four_bar
    lo, hi = fourb.motor_range()
    q = np.linspace(lo, hi, _N_CURVE)
    exact = np.array([fourb.output_from_motor(v) for v in q])
    a, fit_max, fit_rms = fourb.fit_polynomial()
    poly = np.polynomial.Polynomial(a)            # a[i] multiplies q^i (eq. 8's φ)
    fitted = poly(q)
    ratio = np.array([fourb.ratio_at_motor(v) for v in q])
    dpoly = poly.deriv()(q)
    with np.errstate(divide="ignore"):
        ratio_poly = np.where(np.abs(dpoly) > 1e-12, 1.0 / dpoly, np.nan)
    measure = np.array([fourb.singularity_measure(fourb.input_nominal_rad + v) for v in q])
    thr = planar.SINGULARITY_THRESHOLD

    fig, axes = plt.subplots(2, 2, figsize=(12, 8.5), layout="constrained")
    fig.suptitle(f"Ankle four-bar (paper §III-C): {fourb.grashof_class()}; motor range "
                 f"[{lo:.3f}, {hi:.3f}] rad = [{np.rad2deg(lo):.1f}, {np.rad2deg(hi):.1f}] deg")

    ax = axes[0, 0]
    ax.plot(q, exact, lw=2.2, label="exact closed form")
    ax.plot(q, fitted, "--", lw=1.5, label="degree-4 polynomial, eqs. (6)-(8)")
    ax.plot([0.0], [0.0], "ko", ms=5, label="nominal (x$_0$, y$_0$)")
    ax.set(xlabel="motor angle q$_{motor}$ = θ$_0$ − x$_0$ [rad]", ylabel="output angle q$_{out}$ = θ$_2$ − y$_0$ [rad]",
           title="(a) output vs motor: exact and polynomial fit (eqs. 6-8)")
    ax.legend(loc="best")
    ax.grid(alpha=0.3)

    ax = axes[0, 1]
    ax.plot(q, ratio, lw=2.2, label="exact ρ$_4$, eq. (5)")
    ax.plot(q, ratio_poly, "--", lw=1.5, label="implied by polynomial, 1 / p'(q)")
    ax.axhline(kin.four_bar_ratio_nominal, color="0.5", lw=0.8, ls=":",
               label=f"nominal ρ$_4$ = {kin.four_bar_ratio_nominal:.3f}")
    ax.set(xlabel="motor angle q$_{motor}$ [rad]", ylabel=r"$\rho_4 = \dot\theta_0\,/\,\dot\theta_2$ [rad/rad]",
           title=f"(b) velocity ratio ρ$_4$, eq. (5): range [{np.nanmin(ratio):.3f}, {np.nanmax(ratio):.3f}]")
    ax.legend(loc="best")
    ax.grid(alpha=0.3)

    ax = axes[1, 0]
    ax.plot(q, np.rad2deg(fitted - exact), color="C3", lw=1.8)
    ax.axhline(0.0, color="0.5", lw=0.8)
    ax.set(xlabel="motor angle q$_{motor}$ [rad]", ylabel="polynomial − exact [deg]",
           title=f"(c) fit error of eqs. (6)-(8): max {np.rad2deg(fit_max):.3f} deg, "
                 f"rms {np.rad2deg(fit_rms):.3f} deg")
    ax.grid(alpha=0.3)

    ax = axes[1, 1]
    ax.plot(q, measure, lw=2.0, color="C2", label="min(|sin(θ$_1$−θ$_2$)|, |sin(θ$_1$−θ$_0$)|)")
    ax.axhline(thr, color="C3", ls="--", lw=1.2, label=f"singular threshold {thr:g}")
    singular = measure < thr
    if singular.any():
        ax.plot(q[singular], measure[singular], "rx", label="singular")
    ax.set_ylim(0.0, max(1.05 * float(np.nanmax(measure)), 2 * thr))
    ax.set(xlabel="motor angle q$_{motor}$ [rad]", ylabel="singularity measure [-]",
           title=f"(d) singularity measure (0: collinear links): min {np.nanmin(measure):.3f}")
    ax.legend(loc="best")
    ax.grid(alpha=0.3)
    return fig


# ---------------------------------------------------------------------- five-bar (eqs. 2-4)
def _five_bar_points(fb, q1: float, p4: float, theta2: float) -> dict[str, np.ndarray]:
    """Joint points of the five-bar in the plane for actuators (q1, p4) and link-2 angle θ_2."""
    t1 = fb.theta1_0 + q1
    t4 = fb.theta4_0 + p4
    p1 = fb.l1 * planar.unit(t1)
    c = p1 + fb.l2 * planar.unit(theta2)
    p_4 = fb.f + fb.l4 * planar.unit(t4)
    return {"A": np.zeros(2), "P1": p1, "C": c, "F": fb.f, "P4": p_4}


def _xz(p: np.ndarray) -> tuple[float, float]:
    """Plane (u, v) = (z, x) -> plot coordinates (x forward, z up) of the thigh frame."""
    return float(p[1]), float(p[0])


def _draw_five_bar(ax, pts: dict[str, np.ndarray], color, ls="-", label=None, alpha=1.0) -> None:
    for i, (a, b) in enumerate((("A", "P1"), ("P1", "C"), ("F", "P4"), ("P4", "C"))):
        (x0, z0), (x1, z1) = _xz(pts[a]), _xz(pts[b])
        ax.plot([x0, x1], [z0, z1], ls=ls, color=color, lw=2.0 if a in ("A", "F") else 1.4, alpha=alpha,
                label=label if i == 0 else None)
    xs, zs = zip(*(_xz(pts[k]) for k in ("A", "P1", "C", "P4")))
    ax.plot(xs, zs, "o", color=color, ms=4.5, alpha=alpha, mfc="white" if ls != "-" else color)


def _five_bar_figure(plt, kin: LegKinematics):
    fb = kin.five_bar
    fig, axes = plt.subplots(2, 2, figsize=(12.5, 10), layout="constrained")
    fig.suptitle(f"Knee/ankle five-bar (paper §III-B, eqs. 2-4): l$_1$={fb.l1:.4f} m (shank), "
                 f"l$_2$={fb.l2:.3f} m (foot lever), l$_3$={fb.l3:.4f} m (coupler), l$_4$={fb.l4:.3f} m (crank)")
    _five_bar_poses(axes[0, 0], fb)
    q1s, q2s, meas, detj, ends = _five_bar_grids(fb)
    _five_bar_workspace(plt, fig, axes[0, 1], fb, q1s, ends)
    _five_bar_singularity(fig, axes[1, 0], fb, q1s, q2s, meas)
    _five_bar_det_j(fig, axes[1, 1], fb, detj)
    return fig


def _five_bar_poses(ax, fb) -> None:
    """(a) the linkage at a few poses; both assembly branches at the nominal pose."""
    (k_lo, k_hi), (a_lo, a_hi) = fb.q1_range, fb.q2_range
    nominal_crank = float(fb.inverse(0.0, 0.0)[1])
    both = fb.forward_all(0.0, nominal_crank)
    i_nom = planar.branch_index(fb.branch)
    _draw_five_bar(ax, _five_bar_points(fb, 0.0, nominal_crank, both[i_nom]), "k",
                   label=f"nominal (knee 0, ankle 0), branch {fb.branch:+d}")
    if np.isfinite(both[1 - i_nom]):
        _draw_five_bar(ax, _five_bar_points(fb, 0.0, nominal_crank, both[1 - i_nom]), "0.45", ls="--",
                       label=f"nominal actuators, other branch {-fb.branch:+d}")
    # Other poses: fractions of the knee range, ankle towards either limit.
    poses = [(k_lo + f * (k_hi - k_lo), a) for f, a in ((0.3, 0.6 * a_lo), (0.55, 0.5 * a_hi), (0.85, 0.9 * a_hi))]
    for color, (q1, q2) in zip(("C0", "C1", "C2"), poses):
        p4 = float(fb.inverse(q1, q2)[1])
        t2 = fb.forward_all(q1, p4)[i_nom]
        if np.isfinite(t2):
            _draw_five_bar(ax, _five_bar_points(fb, q1, p4, t2), color,
                           label=f"knee {q1:.2f}, ankle {q2:.2f} rad (crank {p4:.2f})")
    ax.plot(*_xz(np.zeros(2)), "ks", ms=7, label="knee A = crank pivot F (coaxial)")
    ax.margins(0.12)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set(xlabel="x (thigh frame, forward) [m]", ylabel="z (thigh frame, up) [m]",
           title="(a) linkage in the thigh plane (eqs. 2-3: A-P1-C and F-P4-D)")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2, fontsize=7.5)
    ax.grid(alpha=0.3)


def _five_bar_grids(fb):
    """Over the (knee, ankle) box: the axes, the singularity measure, det J and the end point C
    (arrays indexed [ankle, knee])."""
    (k_lo, k_hi), (a_lo, a_hi) = fb.q1_range, fb.q2_range
    q1s = np.linspace(k_lo, k_hi, _N_GRID)
    q2s = np.linspace(a_lo, a_hi, _N_GRID)
    meas = np.full((_N_GRID, _N_GRID), np.nan)   # [ankle index, knee index]
    detj = np.full((_N_GRID, _N_GRID), np.nan)
    ends = np.full((_N_GRID, _N_GRID, 2), np.nan)
    for j, q1 in enumerate(q1s):
        for i, q2 in enumerate(q2s):
            ends[i, j] = fb.endpoint(q1, q2)
            p4 = float(fb.inverse(q1, q2)[1])
            if not np.isfinite(p4):
                meas[i, j] = 0.0
                continue
            meas[i, j] = fb.singularity_measure(q1, p4)
            detj[i, j] = float(np.linalg.det(fb.jacobian(q1, p4)))
    return q1s, q2s, meas, detj, ends


def _five_bar_workspace(plt, fig, ax, fb, q1s, ends) -> None:
    """(b) workspace of the end point C."""
    (k_lo, k_hi), (a_lo, a_hi) = fb.q1_range, fb.q2_range
    cmap = plt.get_cmap("viridis")
    for j in range(0, _N_GRID, 4):
        ax.plot(ends[:, j, 1], ends[:, j, 0], color=cmap(j / (_N_GRID - 1)), lw=1.0)
    for i in range(0, _N_GRID, 4):
        ax.plot(ends[i, :, 1], ends[i, :, 0], color="0.6", lw=0.6)
    sc = ax.scatter(ends[..., 1].ravel(), ends[..., 0].ravel(), c=np.broadcast_to(q1s, (_N_GRID, _N_GRID)).ravel(),
                    s=3, cmap=cmap)
    fig.colorbar(sc, ax=ax, label="knee q$_1$ [rad]")
    c0 = fb.endpoint(0.0, 0.0)
    ax.plot(*_xz(c0), "k*", ms=10, label="nominal C")
    ax.plot(*_xz(np.zeros(2)), "ks", ms=6, label="knee A")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set(xlabel="x (thigh frame, forward) [m]", ylabel="z (thigh frame, up) [m]",
           title=f"(b) workspace of C (eq. 2) over knee [{k_lo:.2f}, {k_hi:.2f}] x ankle "
                 f"[{a_lo:.2f}, {a_hi:.2f}] rad")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)


def _box_extent(fb) -> tuple[float, float, float, float]:
    (k_lo, k_hi), (a_lo, a_hi) = fb.q1_range, fb.q2_range
    return (k_lo, k_hi, a_lo, a_hi)


def _five_bar_singularity(fig, ax, fb, q1s, q2s, meas) -> None:
    """(c) singularity measure over the box, the singular grid points marked."""
    thr = planar.SINGULARITY_THRESHOLD
    im = ax.imshow(meas, origin="lower", extent=_box_extent(fb), aspect="auto", cmap="magma", vmin=0.0, vmax=1.0)
    fig.colorbar(im, ax=ax, label="min(|sin(θ$_3$−θ$_2$)|, |sin(θ$_3$−θ$_4$)|) [-]")
    ax.contour(q1s, q2s, meas, levels=[thr], colors="cyan", linewidths=1.2)
    bad = meas < thr
    n_bad = int(bad.sum())
    if n_bad:
        kk, aa = np.meshgrid(q1s, q2s)
        ax.plot(kk[bad], aa[bad], "x", color="cyan", ms=4, label=f"singular (< {thr:g})")
        ax.legend(loc="upper right", fontsize=8)
    ax.plot([0.0], [0.0], "w*", ms=9)
    ax.set(xlabel="knee q$_1$ [rad]", ylabel="ankle q$_2$ [rad]",
           title=f"(c) singularity measure (crank: inverse of eq. 4)\nmin {np.nanmin(meas):.3f}; "
                 f"{n_bad} of {meas.size} grid points singular (< {thr:g})")


def _five_bar_det_j(fig, ax, fb, detj) -> None:
    """(d) det J of the closure over the box."""
    im = ax.imshow(detj, origin="lower", extent=_box_extent(fb), aspect="auto", cmap="coolwarm")
    fig.colorbar(im, ax=ax, label="det J = det ∂(q$_1$, q$_2$)/∂(θ$_1$, θ$_4$) [-]")
    ax.plot([0.0], [0.0], "k*", ms=9)
    ax.set(xlabel="knee q$_1$ [rad]", ylabel="ankle q$_2$ [rad]",
           title=f"(d) det J of the eq. (4) closure over the box\nrange [{np.nanmin(detj):.4f}, {np.nanmax(detj):.4f}]")


# ---------------------------------------------------------------------- differential (eq. 1)
def _differential_figure(plt, kin: LegKinematics):
    cases = [differential.DifferentialParams(1.0, 1.0), differential.DifferentialParams(1.0, 1.5)]
    model = kin.differential
    span = 1.0
    lines = np.linspace(-span, span, 9)
    dense = np.linspace(-span, span, 101)
    fig, axes = plt.subplots(1, 2, figsize=(12, 6.4), layout="constrained")
    fig.suptitle("Hip differential, eq. (1): motor grid (q$_L$, q$_R$) ∈ [−1, 1]$^2$ rad mapped to (roll, pitch)")
    for ax, params, letter in zip(axes, cases, "ab"):
        for k, v in enumerate(lines):
            la = differential.forward(params, np.stack([np.full_like(dense, v), dense], axis=-1))
            ra = differential.forward(params, np.stack([dense, np.full_like(dense, v)], axis=-1))
            ax.plot(la[:, 0], la[:, 1], color="C0", lw=1.0, label="q$_L$ = const" if k == 0 else None)
            ax.plot(ra[:, 0], ra[:, 1], color="C3", lw=1.0, label="q$_R$ = const" if k == 0 else None)
        grid = np.stack(np.meshgrid(lines, lines), axis=-1).reshape(-1, 2)
        mapped = differential.forward(params, grid)
        ax.plot(mapped[:, 0], mapped[:, 1], "k.", ms=3)
        j = differential.jacobian(params)
        for col, color, name in ((0, "C0", "q$_L$"), (1, "C3", "q$_R$")):
            ax.annotate("", xy=(j[0, col], j[1, col]), xytext=(0, 0),
                        arrowprops=dict(arrowstyle="->", color=color, lw=2.0))
            ax.annotate(f"+1 rad {name}", (j[0, col], j[1, col]), xytext=(4, 4), textcoords="offset points",
                        color=color, fontsize=8)
        det = float(np.linalg.det(j))
        text = (f"J = ∂(roll, pitch)/∂(q$_L$, q$_R$)\n"
                f"  [[{j[0, 0]:+.3f}, {j[0, 1]:+.3f}],\n   [{j[1, 0]:+.3f}, {j[1, 1]:+.3f}]]\n"
                f"det J = {det:+.3f}\n"
                f"τ$_{{motor}}$ = J$^T$ τ$_{{out}}$")
        ax.text(0.02, 0.02, text, transform=ax.transAxes, va="bottom", ha="left", family="monospace", fontsize=8.5,
                bbox=dict(boxstyle="round", fc="white", ec="0.7", alpha=0.9))
        tag = " (this model)" if (params.rho_l, params.rho_r) == (model.rho_l, model.rho_r) else ""
        ax.set_aspect("equal", adjustable="datalim")
        ax.margins(0.2)
        ax.set(xlabel="hip roll q$_{roll}$ [rad]", ylabel="hip pitch q$_{pitch}$ [rad]",
               title=f"({letter}) eq. (1), ρ$_L$ = {params.rho_l:g}, ρ$_R$ = {params.rho_r:g}{tag}")
        ax.legend(loc="lower right", fontsize=8)
        ax.grid(alpha=0.3)
    return fig
