"""``heap-model fit``: Lambda (and Pe) of the model from a measured deposit profile.

Weighted least squares of the deposit c_l(x, -1) of :func:`model.solve`
against the measured profile, in log-parameters (ln Lambda, ln Pe) so both
stay positive.  Weights are 1/stderr^2 when the CSV has a ``stderr`` column.
Confidence intervals (95 %) come from the Gauss-Newton covariance
(J^T W J)^{-1} at the optimum; with standard errors it is used as is unless
the reduced chi^2 exceeds 2 (then it is scaled by chi^2_red, and the JSON
says so); without them it is scaled by the residual variance.  The model is
evaluated on fixed march steps (no adaptive refinement) so that it is a
smooth function of the parameters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from heapseg.errors import InputError, check_fraction, check_positive
from heapseg.io import deposit_axes, output_dir, save_figure, write_json

from .compare import _source, deposit_table, kinematics_dict
from .solver import solve, x_steps
from .velocity import exponential

__all__ = ["fit_deposit", "fit", "Fit", "write_fit"]

_LAM_BOUNDS = (1e-3, 20.0)
_PE_BOUNDS = (1.0, 5000.0)
_Z95 = 1.959963984540054


def _model(x, pe, lam, c0, k, nz, xs):
    sol = solve(pe, lam, c0=c0, kinematics=exponential(k), nz=nz, xs=xs, dmax=np.inf)
    return sol.deposit_at(x)


class _LSQ:
    """Result of :func:`_least_squares` (the fields of scipy's OptimizeResult used here)."""

    def __init__(self, x, fun, jac, nfev, success, message):
        self.x, self.fun, self.jac, self.nfev, self.success, self.message = x, fun, jac, nfev, success, message


def _least_squares(fun, x0, lo, hi, diff_step=1e-4, max_iter=60, tol=1e-8):
    """Bounded Levenberg-Marquardt for the one or two log-parameters of the fit.

    Forward-difference Jacobian (relative step ``diff_step``, as scipy's
    least_squares), steps clipped to the bounds; stops when the step or the
    relative cost decrease falls below ``tol``.  A few lines instead of
    importing scipy.optimize (a fifth of `heap-model fit`'s start-up).
    """
    x = np.clip(np.asarray(x0, float), lo, hi)
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    nfev = 0

    def jac_at(x, r):
        nonlocal nfev
        J = np.empty((r.size, x.size))
        for i in range(x.size):
            h = diff_step * max(1.0, abs(x[i]))
            xp = x.copy()
            xp[i] = x[i] + h if x[i] + h <= hi[i] else x[i] - h
            J[:, i] = (fun(xp) - r) / (xp[i] - x[i])
            nfev += 1
        return J

    r = fun(x)
    nfev += 1
    cost = float(r @ r)
    mu = 1e-3
    success, message = False, "maximum number of iterations reached"
    J = jac_at(x, r)
    for _ in range(max_iter):
        g = J.T @ r
        A = J.T @ J
        d = np.diag(A).copy()
        d[d <= 0] = 1.0
        improved = False
        for _ in range(30):
            try:
                step = -np.linalg.solve(A + mu * np.diag(d), g)
            except np.linalg.LinAlgError:
                mu *= 10.0
                continue
            xn = np.clip(x + step, lo, hi)
            rn = fun(xn)
            nfev += 1
            cn = float(rn @ rn)
            if cn < cost:
                improved = True
                break
            mu *= 4.0
        if not improved:
            success, message = True, "no further decrease of the cost"
            break
        dx = float(np.max(np.abs(xn - x)))
        dc = (cost - cn) / max(cost, 1e-300)
        x, r, cost = xn, rn, cn
        mu = max(mu / 3.0, 1e-12)
        J = jac_at(x, r)
        if dx < tol * (1.0 + float(np.max(np.abs(x)))) or dc < tol:
            success, message = True, "converged"
            break
    return _LSQ(x, r, J, nfev, success, message)


def _weights(stderr):
    """1/stderr where stderr is a positive finite number; the others get the median one's weight."""
    if stderr is None:
        return None
    s = np.asarray(stderr, float)
    ok = np.isfinite(s) & (s > 0)
    if ok.all():
        return 1.0 / s
    if ok.any():
        return 1.0 / np.where(ok, s, np.median(s[ok]))
    return None


def _check_samples(x, npar: int) -> None:
    """Enough points, and enough distinct positions along the heap, for ``npar`` parameters."""
    if x.size < npar + 3:
        raise InputError(f"deposit: need at least {npar + 3} points to fit {npar} parameter(s)")
    n_x = int(np.unique(np.round(x, 9)).size)
    if n_x < npar + 3:
        raise InputError(f"deposit: x_norm takes only {n_x} distinct value(s); need at least {npar + 3} "
                         f"positions along the heap to fit {npar} parameter(s)")


def _start(x, c, w, pe, c0, k) -> tuple[float, float]:
    """(Lambda, Pe) of the best point of a small grid on a coarse model (``pe`` fixed unless None)."""
    best = None
    pes = [pe] if pe is not None else [40.0, 120.0, 350.0]
    for lam0 in np.geomspace(0.02, 3.0, 8):
        for pe0 in pes:
            r = c - _model(x, pe0, lam0, c0, k, 48, x_steps(40))
            cost = float(np.sum((r * w) ** 2 if w is not None else r ** 2))
            cost = cost if np.isfinite(cost) else np.inf
            if best is None or cost < best[0]:
                best = (cost, lam0, pe0)
    return best[1], best[2]


def _covariance(jac, weighted: bool, chi2_red: float, npar: int):
    """Gauss-Newton covariance (J^T W J)^{-1} of the log-parameters, scaled as the module doc says.

    Returns the covariance, the condition number of J^T J, the scaling note (or None) and the
    standard errors (inf where the covariance gives none).
    """
    try:
        jtj = jac.T @ jac
        cond = float(np.linalg.cond(jtj))
        cov = np.linalg.inv(jtj)
    except (np.linalg.LinAlgError, ValueError):
        cov = np.full((npar, npar), np.inf)
        cond = float("inf")
    scaled = None
    if not weighted:
        cov = cov * chi2_red
        scaled = "no stderr column: covariance scaled by the residual variance"
    elif chi2_red > 2.0:
        cov = cov * chi2_red
        scaled = f"reduced chi^2 = {chi2_red:.2f} > 2: covariance scaled by it"
    d = np.diag(cov)
    sig = np.sqrt(np.where(np.isfinite(d) & (d >= 0), d, np.inf))
    return cov, cond, scaled, sig


def _unconstrained(th, lo, hi, sig, cis, fix_pe: bool) -> dict:
    """{parameter: why} for each parameter at a search bound, or whose 95 % interval reaches one."""
    out = {}
    names = [("Lambda", _LAM_BOUNDS)] + ([] if fix_pe else [("Pe", _PE_BOUNDS)])
    for i, (name, (b_lo, b_hi)) in enumerate(names):
        at = ("lower", b_lo) if np.isclose(th[i], lo[i], atol=1e-6) else (
            ("upper", b_hi) if np.isclose(th[i], hi[i], atol=1e-6) else None)
        ci = cis[i]
        if at is not None:
            out[name] = f"reached its {at[0]} bound {at[1]:g}"
        elif not np.isfinite(sig[i]) or ci[0] <= b_lo * (1 + 1e-9) or ci[1] >= b_hi * (1 - 1e-9):
            out[name] = f"95 % interval reaches the search bound {b_lo if ci[0] <= b_lo * (1 + 1e-9) else b_hi:g}"
    return out


def _reasons(cond, sig, corr, fix_pe: bool, unconstrained: dict, res) -> list[str]:
    """Why the fit is poorly constrained (empty: it is not)."""
    reasons = []
    if not np.isfinite(cond) or cond > 1e12:
        reasons.append("Jacobian is (nearly) singular: the data do not determine the parameters")
    if not np.all(np.isfinite(sig)) or sig[0] * _Z95 > math.log(1.5):
        reasons.append("Lambda 95 % interval wider than a factor 1.5 either way")
    if not fix_pe and (not np.isfinite(sig[1]) or sig[1] * _Z95 > math.log(2.0)):
        reasons.append("Pe 95 % interval wider than a factor 2 either way")
    if corr is not None and abs(corr) > 0.97:
        reasons.append(f"Lambda and Pe strongly correlated (r = {corr:.3f}); consider fixing --pe")
    for name, why in unconstrained.items():
        reasons.append(f"{name} not determined by the data: {why}")
    if not res.success:
        reasons.append(f"optimizer: {res.message}")
    return reasons


def fit_deposit(x, c, stderr=None, *, pe=None, c0=0.5, k=2.3, nz=96, nx=120) -> dict:
    """Fit Lambda (and Pe unless given) to deposit samples ``c`` at ``x``.

    Returns a dict with ``lambda``, ``pe``, ``lambda_ci``, ``pe_ci`` (95 %),
    ``chi2_red``, ``correlation``, ``poorly_constrained`` and ``reasons``.
    """
    x = np.asarray(x, float)
    c = np.asarray(c, float)
    c0 = check_fraction(c0, "--c0")
    if not 0.0 < c0 < 1.0:
        raise InputError(f"--c0 = {c0:g}: a feed of one species does not segregate, so Lambda and Pe cannot be "
                         f"fitted; give the inlet light fraction strictly between 0 and 1")
    k = check_positive(k, "--k")
    fix_pe = pe is not None
    if fix_pe:
        pe = check_positive(pe, "--pe")
    w = _weights(stderr)
    xs = x_steps(nx)
    npar = 1 if fix_pe else 2
    _check_samples(x, npar)

    def unpack(th):
        lam = math.exp(th[0])
        return lam, (pe if fix_pe else math.exp(th[1]))

    def resid(th):
        lam, p = unpack(th)
        r = c - _model(x, p, lam, c0, k, nz, xs)
        r = r * w if w is not None else r
        return np.where(np.isfinite(r), r, 1e6)  # a model that failed somewhere is a bad fit, not a crash

    lam0, pe0 = _start(x, c, w, pe, c0, k)
    th0 = [math.log(lam0)] + ([] if fix_pe else [math.log(pe0)])
    lo = [math.log(_LAM_BOUNDS[0])] + ([] if fix_pe else [math.log(_PE_BOUNDS[0])])
    hi = [math.log(_LAM_BOUNDS[1])] + ([] if fix_pe else [math.log(_PE_BOUNDS[1])])
    res = _least_squares(resid, th0, lo, hi, diff_step=1e-4)
    th = res.x
    lam, pe_fit = unpack(th)
    n = x.size
    chi2 = float(np.sum(res.fun ** 2))
    dof = max(n - npar, 1)
    chi2_red = chi2 / dof
    cov, cond, scaled, sig = _covariance(res.jac, w is not None, chi2_red, npar)
    lam_ci = _log_ci(lam, sig[0], _LAM_BOUNDS)
    pe_ci = corr = None
    if not fix_pe:
        pe_ci = _log_ci(pe_fit, sig[1], _PE_BOUNDS)
        if 0 < sig[0] < np.inf and 0 < sig[1] < np.inf and np.isfinite(cov[0, 1]):
            corr = float(np.clip(cov[0, 1] / (sig[0] * sig[1]), -1.0, 1.0))
    unconstrained = _unconstrained(th, lo, hi, sig, [lam_ci, pe_ci], fix_pe)
    reasons = _reasons(cond, sig, corr, fix_pe, unconstrained, res)
    return {
        "lambda": lam, "pe": pe_fit, "lambda_ci": lam_ci, "pe_ci": pe_ci,
        "confidence": 0.95, "pe_source": "given" if fix_pe else "fitted",
        "lambda_rel_se": float(sig[0]), "pe_rel_se": None if fix_pe else float(sig[1]),
        "correlation": corr, "chi2": chi2, "chi2_red": chi2_red, "dof": dof, "n_points": int(n),
        "weighted": w is not None, "covariance_note": scaled,
        "rms": float(np.sqrt(np.mean((c - _model(x, pe_fit, lam, c0, k, nz, xs)) ** 2))),
        "poorly_constrained": bool(reasons), "reasons": reasons, "unconstrained": unconstrained,
        "bounds": {"lambda": list(_LAM_BOUNDS), "pe": list(_PE_BOUNDS)},
        "c0": c0, "k": k, "nfev": int(res.nfev),
    }


def _log_ci(value: float, sig: float, bounds) -> list:
    """95 % interval value * exp(+-z sig) of a log-parameter, clipped to the search bounds
    (an infinite or huge sig gives the bounds, never an overflow)."""
    lo, hi = bounds
    if not np.isfinite(sig):
        return [float(lo), float(hi)]
    step = min(_Z95 * float(sig), 700.0)
    return [max(float(lo), value * math.exp(-step)), min(float(hi), value * math.exp(step))]


@dataclass(frozen=True)
class Fit:
    """Least-squares Lambda (and Pe) of a deposit profile, with 95 % intervals.

    Attributes
    ----------
    result : dict
        :func:`fit_deposit`'s dict plus ``sd`` (S_D = Λ δ²/L when δ and L are known), as
        ``fit.json`` holds it; its entries are attributes too (``fit.pe``, ``fit.lam``, ...).
    inputs : dict
        The fixed inputs (``c0``, ``k``, ``delta``, ``L``, ``pe`` when fixed) with their sources.
    solution : Solution
        The model at the optimum.
    deposit : DataFrame
        The deposit fitted.
    """

    result: dict
    inputs: dict
    solution: object = field(repr=False)
    deposit: pd.DataFrame = field(repr=False)

    @property
    def lam(self) -> float:
        return self.result["lambda"]

    @property
    def pe(self) -> float:
        return self.result["pe"]

    @property
    def lam_ci(self):
        return self.result["lambda_ci"]

    @property
    def pe_ci(self):
        return self.result["pe_ci"]

    @property
    def sd(self):
        return self.result.get("sd")

    @property
    def poorly_constrained(self) -> bool:
        return self.result["poorly_constrained"]

    # -- the other numbers of fit.json as attributes (``result`` keeps them as a dict) --
    rms = property(lambda self: self.result["rms"], doc="RMS of measured minus fitted deposit")
    chi2 = property(lambda self: self.result["chi2"], doc="chi-squared at the optimum")
    chi2_red = property(lambda self: self.result["chi2_red"], doc="reduced chi-squared")
    dof = property(lambda self: self.result["dof"], doc="degrees of freedom")
    n_points = property(lambda self: self.result["n_points"], doc="deposit points fitted")
    c0 = property(lambda self: self.result["c0"], doc="inlet light fraction")
    k = property(lambda self: self.result["k"], doc="velocity-profile exponent")
    pe_source = property(lambda self: self.result["pe_source"], doc='"fitted" or "given"')
    correlation = property(lambda self: self.result["correlation"], doc="correlation of Lambda and Pe")
    reasons = property(lambda self: list(self.result["reasons"]), doc="why poorly constrained")
    sd_ci = property(lambda self: self.result.get("sd_ci"), doc="95 % interval of S_D (None: delta, L unknown)")
    sd_unit = property(lambda self: self.result.get("sd_unit"), doc="length unit of S_D")
    delta = property(lambda self: self.result.get("delta"), doc="delta used for S_D")
    L = property(lambda self: self.result.get("L"), doc="L used for S_D")

    def to_dict(self) -> dict:
        """The numbers as ``fit.json`` holds them."""
        return dict(self.result)

    def figure(self, ax=None):
        """The measured deposit with the best fit (see :func:`fit_figure`).

        Parameters
        ----------
        ax : matplotlib.axes.Axes, optional
            Where to draw; default a new figure.

        Returns
        -------
        matplotlib.figure.Figure
            The figure drawn on.
        """
        return fit_figure(self.solution, self.deposit, self.to_dict(), ax=ax).figure


def fit(deposit, *, pe=None, kinematics=None, depth=None, length=None, c0=0.5, k=None) -> Fit:
    """Fit Lambda (and Pe unless given) of the model to a deposit profile.

    Parameters
    ----------
    deposit : DataFrame or path
        ``x_norm, c_light[, stderr]``.
    pe : float, optional
        Fix Pe (fit Lambda only).
    kinematics : Kinematics, dict or path, optional
        delta and L (for S_D, in its units) and k.
    depth, length : float, optional
        delta and L (m) instead.
    c0, k : float
        Inlet light concentration; velocity-profile exponent (default: the kinematics' k, else 2.3).
    """
    dep = deposit_table(deposit)
    delta = L = None
    unit = "m"
    inputs = {"c0": {"value": check_fraction(c0, "c0"), "source": "given"}}
    if kinematics is not None:
        kin = kinematics_dict(kinematics)
        src = kin.get("_path", "kinematics")
        unit = "m" if kin["units"] == "m,s" else "px"
        d_, L_ = kin.get("delta"), kin.get("L")
        delta = float(d_) if d_ is not None and np.isfinite(float(d_)) else None
        L = float(L_) if L_ is not None and np.isfinite(float(L_)) else None
        for key, v in (("delta", delta), ("L", L)):
            if v is not None:
                inputs[key] = {"value": v, "unit": unit, "source": f"measured ({src})"}
        if k is None and kin.get("k") is not None and np.isfinite(float(kin["k"])):
            k = float(kin["k"])
            inputs["k"] = {"value": k, "source": f"measured ({src})"}
    if depth is not None or length is not None:
        if kinematics is not None and unit == "px":
            raise InputError("depth/length (SI) cannot be combined with a px,frame kinematics")
        if depth is not None:
            delta = check_positive(depth, "depth")
            inputs["delta"] = {"value": delta, "unit": "m", "source": "given"}
        if length is not None:
            L = check_positive(length, "length")
            inputs["L"] = {"value": L, "unit": "m", "source": "given"}
    if k is None:
        k = 2.3
        inputs["k"] = {"value": k, "source": "default"}
    else:
        k = check_positive(k, "k")
        inputs.setdefault("k", {"value": k, "source": "given"})
    if pe is not None:
        inputs["pe"] = {"value": check_positive(pe, "pe"), "source": "given"}
    r = fit_deposit(dep.x_norm, dep.c_light, dep["stderr"] if "stderr" in dep.columns else None,
                    pe=pe, c0=c0, k=k)
    if delta and L:
        r["sd"] = r["lambda"] * delta ** 2 / L
        r["sd_ci"] = [v * delta ** 2 / L for v in r["lambda_ci"]]
        r["sd_unit"] = unit
        r["sd_note"] = "S_D = Lambda delta^2 / L with delta and L taken as exact"
        r["delta"], r["L"] = delta, L
    else:
        r["sd"] = None
        r["sd_note"] = "delta and L unknown (give kinematics, or depth and length)"
    r["deposit_file"] = _source(deposit)
    sol = solve(r["pe"], r["lambda"], c0=r["c0"], kinematics=exponential(k))
    return Fit(result=r, inputs=inputs, solution=sol, deposit=dep)


def write_fit(out, f: Fit) -> None:
    """``fit.json`` and ``fit.png`` into ``out``, atomically.

    Parameters
    ----------
    out : str or Path
        Output folder (created if needed).
    f : Fit
        What :func:`fit` returned.
    """
    with output_dir(out) as tmp:
        write_json(tmp / "fit.json", f.to_dict())
        save_figure(f.figure(), tmp / "fit.png", tight=False)  # (margins fixed below: drawn once)


def fit_figure(sol, dep, r, ax=None):
    """Deposit profile with the best-fit model deposit and the fitted numbers.

    Parameters
    ----------
    sol : Solution
        The model's solution at the best fit.
    dep : DataFrame
        The measured deposit, ``x_norm, c_light[, stderr]``.
    r : dict
        :meth:`Fit.to_dict` (``fit.json``).
    ax : matplotlib.axes.Axes, optional
        Where to draw; default the axes of a new 6.4 x 4.2 in figure drawn by Agg
        alone (no pyplot), with margins fixed so that it is saved without a tight bbox.

    Returns
    -------
    matplotlib.axes.Axes
        ``ax``, or the new axes (``.figure`` is its figure).
    """
    ax = deposit_axes(ax)
    if "stderr" in dep.columns:
        ax.errorbar(dep.x_norm, dep.c_light, yerr=dep["stderr"].fillna(0), fmt="o", ms=3.5,
                    color="tab:blue", elinewidth=0.8, label="measured deposit")
    else:
        ax.plot(dep.x_norm, dep.c_light, "o", ms=3.5, color="tab:blue", label="measured deposit")
    ax.plot(sol.x, sol.deposit, "k-", lw=1.8, label="best fit")
    lines = [rf"$\Lambda$ = {r['lambda']:.3g} [{r['lambda_ci'][0]:.3g}, {r['lambda_ci'][1]:.3g}]"]
    if r["pe_ci"] is not None:
        lines.append(f"Pe = {r['pe']:.3g} [{r['pe_ci'][0]:.3g}, {r['pe_ci'][1]:.3g}]")
    else:
        lines.append(f"Pe = {r['pe']:.3g} (given)")
    if r.get("sd") is not None:
        lines.append(f"$S_D$ = {r['sd']:.3g} {r['sd_unit']}")
    lines.append(rf"$\chi^2_\nu$ = {r['chi2_red']:.2f}, RMS = {r['rms']:.3f} (95 % CI)")
    if r["poorly_constrained"]:
        lines.append("POORLY CONSTRAINED")
    ax.text(0.02, 0.97, "\n".join(lines), transform=ax.transAxes, ha="left", va="top", fontsize=8,
            bbox=dict(boxstyle="round", fc="white", ec="0.7", alpha=0.9))
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.05)
    ax.set_xlabel(r"$x/L$")
    ax.set_ylabel(r"light concentration $c_l(x/L, z/\delta=-1)$")
    ax.legend(loc="lower left", frameon=False)
    ax.grid(alpha=0.3)
    return ax
