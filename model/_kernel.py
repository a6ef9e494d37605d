"""Compiled inner loop of the steady march (numba; cached on disk after first use).

Finite volumes in z, an L-stable two-stage SDIRK (Alexander 1977, order 2,
stiffly accurate) in x, one Newton iteration loop with a tridiagonal (Thomas)
solve per stage.  The state marched is the streamwise flux per cell,
m_j = a(x) U_j c_j (conservative form of eq. 4.2); see :mod:`model.solver`.

Face flux (seg + diffusion + w advection) between cells L (below) and R:
central flux plus a smooth hybrid correction that becomes upwinding only
where the local cell Peclet number of the secant speed exceeds ~2 (see
:func:`_face`); exactly symmetric under the species swap (c -> 1 - c,
Lam -> -Lam).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

GAMMA = 1.0 - 1.0 / math.sqrt(2.0)


@njit(cache=True, inline="always")
def _bern(p):
    """B(p) = p/(e^p - 1) and B'(p), stable for all p."""
    if abs(p) < 1e-4:
        return 1.0 - 0.5 * p + p * p / 12.0, -0.5 + p / 6.0
    if p > 0.0:
        e = math.exp(-p)
        b = p * e / (-math.expm1(-p))
    else:
        b = p / math.expm1(p)
    db = (b / p) * (1.0 - b - p)
    return b, db


@njit(cache=True, inline="always")
def _lam(c, tab):
    n = tab.shape[0]
    t = c * (n - 1)
    if t <= 0.0:
        return tab[0], 0.0
    if t >= n - 1:
        return tab[n - 1], 0.0
    i = int(t)
    if i > n - 2:
        i = n - 2
    fr = t - i
    s = tab[i + 1] - tab[i]
    return tab[i] + s * fr, s * (n - 1)


@njit(cache=True)
def _face(cl, cr, wf, hf, pe, dz, tab):
    """Face flux J (light, upward) and its derivatives wrt c_L, c_R.

    The flux function is f(c) = w c + beta c (1 - c), beta = Lam(cm) h, and

        J = [f(c_L) + f(c_R)]/2 - (D/dz) A(Q) (c_R - c_L),
        A(Q) = (1 + (Q/2)^8)^(1/8),  Q = s dz / D,
        s = (f(c_R) - f(c_L))/(c_R - c_L) = w + beta (1 - c_L - c_R).

    A >= max(1, |Q|/2) keeps the scheme monotone at any cell Peclet number
    (it tends to the upwind Roe flux, which picks the Godunov flux for the
    stable light-over-heavy jumps segregation makes); A - 1 = O(Q^8) keeps it
    central, hence second order, where fronts are resolved.  This is the
    Scharfetter-Gummel idea, A = (Q/2) coth(Q/2), with a sharper switch
    (SG adds O(Q^2) numerical diffusion).  Symmetric under the species swap.
    """
    cm = 0.5 * (cl + cr)
    lam, dlam = _lam(cm, tab)
    k = pe * dz
    dd = 1.0 / k
    beta = lam * hf
    dbeta = 0.5 * hf * dlam          # d beta / d c_L = d beta / d c_R
    gsum = 0.5 * (cl * (1.0 - cl) + cr * (1.0 - cr))
    sp = wf + beta * (1.0 - cl - cr)
    q = 0.5 * k * sp
    q2 = q * q
    q4 = q2 * q2
    r = 1.0 + q4 * q4
    A = math.sqrt(math.sqrt(math.sqrt(r)))   # (1 + (Q/2)^8)^(1/8)
    dA = 0.5 * q4 * q2 * q * A / r            # dA/dQ = (Q/2)^7 / 2 * r^(-7/8)
    dc = cr - cl
    j = wf * cm + beta * gsum - dd * A * dc
    dq_l = k * (-beta + (1.0 - cl - cr) * dbeta)
    dq_r = dq_l
    common = 0.5 * wf + dbeta * gsum
    j_l = common + 0.5 * beta * (1.0 - 2.0 * cl) + dd * A - dd * dc * dA * dq_l
    j_r = common + 0.5 * beta * (1.0 - 2.0 * cr) - dd * A - dd * dc * dA * dq_r
    return j, j_l, j_r


@njit(cache=True)
def _face_flux(cl, cr, wf, hf, pe, dz, tab):
    """The face flux J of :func:`_face` without its derivatives."""
    cm = 0.5 * (cl + cr)
    lam, _ = _lam(cm, tab)
    k = pe * dz
    beta = lam * hf
    gsum = 0.5 * (cl * (1.0 - cl) + cr * (1.0 - cr))
    q = 0.5 * k * (wf + beta * (1.0 - cl - cr))
    q2 = q * q
    q4 = q2 * q2
    A = math.sqrt(math.sqrt(math.sqrt(1.0 + q4 * q4)))
    return wf * cm + beta * gsum - A * (cr - cl) / k


@njit(cache=True, inline="always")
def _bottom(c, a, pe, gb, tab):
    """Boundary value c(-1) from the zero seg+diffusion flux of eq. 4.3 across
    the bottom half cell: logit c(-1) = logit c_0 - Pe Lam h dz/2 (exact for a
    locally constant h*Lam), and its derivative wrt c_0."""
    lam, dlam = _lam(c, tab)
    e = pe * lam * a * gb   # gb already includes the half-cell width
    if e >= 0.0:
        t = math.exp(-e)
        den = c * t + 1.0 - c
        cb = c * t / den
        dcb = t / (den * den)
    else:
        t = math.exp(e)
        den = c + (1.0 - c) * t
        cb = c / den
        dcb = t / (den * den)
    dcb -= cb * (1.0 - cb) * pe * dlam * a * gb
    return cb, dcb


@njit(cache=True)
def _fluxes(c, a, nz, dz, pe, wf, gc, gb, wb, tab, jf, dl, dr):
    # dz: centre-to-centre distances (nz - 1)
    """Fill face fluxes jf[0..nz] (0 = bottom, nz = top) and derivatives."""
    cb, dcb = _bottom(c[0], a, pe, gb, tab)
    jf[0] = wb * cb
    dl[0] = 0.0
    dr[0] = wb * dcb
    for f in range(1, nz):
        j, jl, jr = _face(c[f - 1], c[f], wf[f], a * gc[f - 1], pe, dz[f - 1], tab)
        jf[f] = j
        dl[f] = jl
        dr[f] = jr
    jf[nz] = 0.0
    dl[nz] = 0.0
    dr[nz] = 0.0
    return cb


@njit(cache=True)
def _fluxes_only(c, a, nz, dz, pe, wf, gc, gb, wb, tab, jf):
    """Face fluxes jf[0..nz] without derivatives (the converged state)."""
    cb, _ = _bottom(c[0], a, pe, gb, tab)
    jf[0] = wb * cb
    for f in range(1, nz):
        jf[f] = _face_flux(c[f - 1], c[f], wf[f], a * gc[f - 1], pe, dz[f - 1], tab)
    jf[nz] = 0.0
    return cb


@njit(cache=True)
def _stage(c, rhs, a, coef, aU, nz, dz, pe, wf, gc, gb, wb, tab, tol, maxit,
           jf, dl, dr, sub, dia, sup, res):
    """Newton solve of a U c - rhs + coef (J_{j+1/2} - J_{j-1/2}) = 0 in place.

    On return ``jf`` holds the fluxes of the returned ``c`` (the last update
    was below ``tol``) and ``res[0]`` the bottom value c(-1) of that state."""
    step = 1.0
    for it in range(maxit + 1):
        if step < tol:
            # converged: the fluxes of this state (no Jacobian needed)
            res[0] = _fluxes_only(c, a, nz, dz, pe, wf, gc, gb, wb, tab, jf)
            return it
        _fluxes(c, a, nz, dz, pe, wf, gc, gb, wb, tab, jf, dl, dr)
        if it == maxit:
            break
        for j in range(nz):
            res[j] = aU[j] * c[j] - rhs[j] + coef * (jf[j + 1] - jf[j])
            dia[j] = aU[j] + coef * (dl[j + 1] - dr[j])
            sup[j] = coef * dr[j + 1]
            sub[j] = -coef * dl[j]
        # Thomas algorithm: sub[j] c_{j-1} + dia[j] c_j + sup[j] c_{j+1} = -res
        for j in range(1, nz):
            w = sub[j] / dia[j - 1]
            dia[j] -= w * sup[j - 1]
            res[j] -= w * res[j - 1]
        res[nz - 1] = res[nz - 1] / dia[nz - 1]
        for j in range(nz - 2, -1, -1):
            res[j] = (res[j] - sup[j] * res[j + 1]) / dia[j]
        step = 0.0
        for j in range(nz):
            c[j] -= res[j]
            if abs(res[j]) > step:
                step = abs(res[j])
    return -1


@njit(cache=True)
def _sdirk_step(m, c, xa, dx, heap, U, nz, dz, pe, wf, gc, gb, wb, tab, tol, maxit,
                c1, c2, mn, rhs, g1, aU, jf, dl, dr, sub, dia, sup, res):
    """One SDIRK2 step from flux state m (guess c) at xa over dx.

    Writes stage-1 field c1, end field c2 and the new flux state mn; returns
    (deposit at stage 1, deposit at the end, Newton iterations or -1)."""
    g = GAMMA
    coef = g * dx
    a1 = (1.0 - (xa + g * dx)) if heap else 1.0
    for j in range(nz):
        aU[j] = a1 * U[j]
        rhs[j] = m[j]
        c1[j] = c[j]
    it1 = _stage(c1, rhs, a1, coef, aU, nz, dz, pe, wf, gc, gb, wb, tab, tol, maxit,
                 jf, dl, dr, sub, dia, sup, res)
    if it1 < 0:
        return 0.0, 0.0, -1
    cb1 = res[0]
    for j in range(nz):
        g1[j] = -(jf[j + 1] - jf[j])
    a2 = (1.0 - (xa + dx)) if heap else 1.0
    for j in range(nz):
        aU[j] = a2 * U[j]
        rhs[j] = m[j] + (1.0 - g) * dx * g1[j]
        c2[j] = c1[j] + (c1[j] - c[j]) * (1.0 - g) / g
    it2 = _stage(c2, rhs, a2, coef, aU, nz, dz, pe, wf, gc, gb, wb, tab, tol, maxit,
                 jf, dl, dr, sub, dia, sup, res)
    if it2 < 0:
        return 0.0, 0.0, -1
    cb2 = res[0]
    # exact bookkeeping: new flux = rhs + g dx G(c2); summed over j it telescopes
    for j in range(nz):
        mn[j] = rhs[j] - coef * (jf[j + 1] - jf[j])
    return cb1, cb2, max(it1, it2)


@njit(cache=True)
def march(pe, tab, U, dz, wf, gc, gb, wb, heap, c0, xs, tol, maxit, dmax, cap):
    """March from x = xs[0] (c = c0) to xs[-1]; xs gives the largest steps.

    Step control: a step whose stage value departs from the linear
    interpolant of its ends by more than ``dmax`` (anywhere in the column), or
    whose field leaves [0, 1], is shortened (down to 1e-9); the next step
    grows by up to 2x.  The steps in xs are the longest allowed.

    Returns (xo, co (n, nz), dep, wts, m_end, n_stations, worst iterations);
    worst = -1 on Newton failure.  Stations: x0, then per step the stage point
    x + g dx (weight (1-g) dx) and the step end (weight g dx).
    """
    nz = U.shape[0]
    g = GAMMA
    xo = np.empty(cap)
    co = np.empty((cap, nz))
    dep = np.empty(cap)
    wts = np.empty(cap)
    jf = np.empty(nz + 1)
    dl = np.empty(nz + 1)
    dr = np.empty(nz + 1)
    sub = np.empty(nz)
    dia = np.empty(nz)
    sup = np.empty(nz)
    res = np.empty(nz)
    aU = np.empty(nz)
    m = np.empty(nz)
    mn = np.empty(nz)
    rhs = np.empty(nz)
    g1 = np.empty(nz)
    c = np.empty(nz)
    c1 = np.empty(nz)
    c2 = np.empty(nz)
    a0 = (1.0 - xs[0]) if heap else 1.0
    for j in range(nz):
        c[j] = c0
        m[j] = a0 * U[j] * c0
    xo[0] = xs[0]
    co[0, :] = c
    dep[0] = c0
    wts[0] = 0.0
    ns = 1
    worst = 0
    dxa = xs[1] - xs[0]
    for i in range(xs.shape[0] - 1):
        xa = xs[i]
        xb = xs[i + 1]
        while xa < xb:
            dx = min(dxa, xb - xa)
            cb1, cb2, it = _sdirk_step(m, c, xa, dx, heap, U, nz, dz, pe, wf, gc, gb, wb,
                                       tab, tol, maxit, c1, c2, mn, rhs, g1, aU,
                                       jf, dl, dr, sub, dia, sup, res)
            # error indicator: the stage value against the linear interpolant of
            # the step ends, ~ g (1 - g)/2 dx^2 c_xx, over the whole column
            err = 0.0
            inside = True
            if it >= 0:
                for j in range(nz):
                    e = abs(c1[j] - (c[j] + g * (c2[j] - c[j])))
                    if e > err:
                        err = e
                    # SDIRK2 is L-stable but not positivity preserving: a step that
                    # leaves [0, 1] is too long for a front passing through the layer
                    if c1[j] < -1e-7 or c1[j] > 1.0 + 1e-7 or c2[j] < -1e-7 or c2[j] > 1.0 + 1e-7:
                        inside = False
            ok = it >= 0 and err <= dmax and inside
            if not ok and dx > 1e-9 and ns + 2 < cap:
                if it < 0 or not inside:
                    dxa = 0.5 * dx
                else:
                    dxa = dx * max(0.2, 0.9 * math.sqrt(dmax / err))
                continue
            if it < 0:
                return xo, co, dep, wts, m, ns, -1
            worst = max(worst, it)
            if ns + 2 > cap:
                return xo, co, dep, wts, m, ns, -2
            xo[ns] = xa + g * dx
            co[ns, :] = c1
            dep[ns] = cb1
            wts[ns] = (1.0 - g) * dx
            xo[ns + 1] = xa + dx
            co[ns + 1, :] = c2
            dep[ns + 1] = cb2
            wts[ns + 1] = g * dx
            ns += 2
            for j in range(nz):
                m[j] = mn[j]
                c[j] = c2[j]
            xa = xa + dx
            if xb - xa < 1e-14 * max(1.0, abs(xb)):
                xa = xb
            grow = 2.0 if err <= 0.0 else min(2.0, 0.9 * math.sqrt(dmax / err))
            if dx == min(dxa, xb - xa + dx) or grow > 1.0:
                dxa = max(dx * max(grow, 0.5), 1e-9)
    return xo, co, dep, wts, m, ns, worst
