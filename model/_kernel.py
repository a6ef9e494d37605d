"""Compiled inner loop of the steady march (numba; cached on disk after first use).

Finite volumes in z, an L-stable two-stage SDIRK (Alexander 1977, order 2,
stiffly accurate) in x, one Newton iteration loop with a banded solve per
stage (tridiagonal Thomas for the second-order fluxes, pentadiagonal with the
fourth-order correction of :func:`_fluxes4`).  The state marched is the streamwise flux per cell,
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
    (With ``order4`` the fluxes come from :func:`_fluxes4` instead.)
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
def _fluxes4(c, a, nz, dz, pe, wf, gc, gb, wb, tab, jf, dl, dr, dll, drr, cb, kc, gpf, deriv):
    """Face fluxes of the fourth-order scheme (and their derivatives if ``deriv``).

    J = J_2(c) + s [J_4(c_bar) - J_c(c)]: the second-order hybrid flux of
    :func:`_face` plus, on the interior faces 2 .. nz-2, the difference between
    the fourth-order central flux of the plain cell averages c_bar and the
    second-order central flux.  c_bar_j = c_j - kc_j (c_{j+1} - c_{j-1}) undoes
    the u-weighting of the marched cell values (c_j = m_j / (a U_j) is the
    average weighted by u ~ f(z): c_j = c_bar_j + (h^2/12) (f'/f) c' + O(h^4));
    J_4 takes the face value (7 (c_a + c_b) - (c_l + c_r))/12, the gradient
    (15 (c_b - c_a) - (c_r - c_l))/(12 h) and the shear at the face point.
    s = 1/(1 + (Q/2)^8) switches the correction off where a front is not
    resolved (cell Peclet number Q > 2), where the hybrid flux turns upwind.
    Derivatives: exact in c[f-2..f+1] with c_bar's own correction (relative
    size ~ k h / 24) and s held fixed.  Returns c(-1).
    """
    cbot, dcb = _bottom(c[0], a, pe, gb, tab)
    jf[0] = wb * cbot
    dl[0] = 0.0
    dr[0] = wb * dcb
    jf[nz] = 0.0
    dl[nz] = 0.0
    dr[nz] = 0.0
    cb[0] = c[0]
    cb[nz - 1] = c[nz - 1]
    for j in range(1, nz - 1):
        cb[j] = c[j] - kc[j] * (c[j + 1] - c[j - 1])
    const = tab.shape[0] == 2 and tab[0] == tab[1]
    for f in range(1, nz):
        cl = c[f - 1]
        cr = c[f]
        h = dz[f - 1]
        k = pe * h
        dd = 1.0 / k
        cm = 0.5 * (cl + cr)
        lam, dlam = _lam(cm, tab)
        hf = a * gc[f - 1]
        beta = lam * hf
        dbeta = 0.5 * hf * dlam
        gsum = 0.5 * (cl * (1.0 - cl) + cr * (1.0 - cr))
        wff = wf[f]
        q = 0.5 * k * (wff + beta * (1.0 - cl - cr))
        q2 = q * q
        q4 = q2 * q2
        r8 = 1.0 + q4 * q4
        A = math.sqrt(math.sqrt(math.sqrt(r8)))
        dc = cr - cl
        jc = wff * cm + beta * gsum - dd * dc      # central second-order flux
        j = jc - dd * (A - 1.0) * dc
        if deriv:
            dA = 0.5 * q4 * q2 * q * A / r8
            dq = k * (-beta + (1.0 - cl - cr) * dbeta)
            common = 0.5 * wff + dbeta * gsum
            jl = common + 0.5 * beta * (1.0 - 2.0 * cl) + dd * A - dd * dc * dA * dq
            jr = common + 0.5 * beta * (1.0 - 2.0 * cr) - dd * A - dd * dc * dA * dq
        if 2 <= f <= nz - 2:
            l = cb[f - 2]
            ca = cb[f - 1]
            b = cb[f]
            r = cb[f + 1]
            cf4 = (7.0 * (ca + b) - (l + r)) * (1.0 / 12.0)
            g4 = (15.0 * (b - ca) - (r - l)) * (dd / 12.0)
            lam4 = lam
            if not const:
                lam4, _ = _lam(cf4, tab)
            beta4 = lam4 * a * gpf[f]
            j4 = wff * cf4 + beta4 * cf4 * (1.0 - cf4) - g4
            sw = 1.0 / r8
            j += sw * (j4 - jc)
            if deriv:
                s4 = wff + beta4 * (1.0 - 2.0 * cf4)
                e12 = dd / 12.0
                d4a = s4 * (7.0 / 12.0) + 15.0 * e12
                d4b = s4 * (7.0 / 12.0) - 15.0 * e12
                d2l = 0.5 * wff + 0.5 * beta * (1.0 - 2.0 * cl) + dd
                d2r = 0.5 * wff + 0.5 * beta * (1.0 - 2.0 * cr) - dd
                jl += sw * (d4a - d2l)
                jr += sw * (d4b - d2r)
                dll[f] = sw * (-s4 / 12.0 - e12)
                drr[f] = sw * (-s4 / 12.0 + e12)
        elif deriv:
            dll[f] = 0.0
            drr[f] = 0.0
        jf[f] = j
        if deriv:
            dl[f] = jl
            dr[f] = jr
    if deriv:
        dll[0] = 0.0
        drr[0] = 0.0
        dll[nz] = 0.0
        drr[nz] = 0.0
    return cbot


@njit(cache=True)
def _stage(c, rhs, a, coef, aU, nz, dz, pe, wf, gc, gb, wb, tab, tol, maxit,
           jf, dl, dr, sub, dia, sup, res, aux, order4, w4):
    """Newton solve of a U c - rhs + coef (J_{j+1/2} - J_{j-1/2}) = 0 in place.

    Converged when the Newton update is below ``tol``; on return ``jf`` holds
    the fluxes of the returned ``c``, updated linearly from the last Jacobian
    evaluation (no extra flux evaluation), and ``res[0]`` its bottom value c(-1).
    With ``order4`` the face fluxes carry the fourth-order correction of
    :func:`_fluxes4` and the Newton matrix is pentadiagonal."""
    cb = w4[0]
    dll = w4[1]
    drr = w4[2]
    sub2 = w4[3]
    sup2 = w4[4]
    for it in range(maxit + 1):
        if order4:
            cbot = _fluxes4(c, a, nz, dz, pe, wf, gc, gb, wb, tab, jf, dl, dr, dll, drr,
                            cb, aux[0], aux[1], True)
        else:
            cbot = _fluxes(c, a, nz, dz, pe, wf, gc, gb, wb, tab, jf, dl, dr)
        if it == maxit:
            break
        if not order4:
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
        else:
            # row j: J_{j+1} - J_j; face f depends on c[f-2], c[f-1], c[f], c[f+1]
            for j in range(nz):
                res[j] = aU[j] * c[j] - rhs[j] + coef * (jf[j + 1] - jf[j])
                dia[j] = aU[j] + coef * (dl[j + 1] - dr[j])
                sup[j] = coef * (dr[j + 1] - drr[j])
                sub[j] = coef * (dll[j + 1] - dl[j])
                sub2[j] = -coef * dll[j]
                sup2[j] = coef * drr[j + 1]
            # banded Gaussian elimination (no pivoting: diagonally dominant)
            for j in range(nz):
                p = dia[j]
                if j + 1 < nz:
                    w = sub[j + 1] / p
                    dia[j + 1] -= w * sup[j]
                    sup[j + 1] -= w * sup2[j]
                    res[j + 1] -= w * res[j]
                if j + 2 < nz:
                    w = sub2[j + 2] / p
                    sub[j + 2] -= w * sup[j]
                    dia[j + 2] -= w * sup2[j]
                    res[j + 2] -= w * res[j]
            res[nz - 1] = res[nz - 1] / dia[nz - 1]
            res[nz - 2] = (res[nz - 2] - sup[nz - 2] * res[nz - 1]) / dia[nz - 2]
            for j in range(nz - 3, -1, -1):
                res[j] = (res[j] - sup[j] * res[j + 1] - sup2[j] * res[j + 2]) / dia[j]
        step = 0.0
        for j in range(nz):
            c[j] -= res[j]
            if abs(res[j]) > step:
                step = abs(res[j])
        if step < tol:
            # converged: the fluxes of the updated state to second order in the
            # update (below tol) from the Jacobian, instead of evaluating them
            # again; the march's bookkeeping is exactly conservative with any jf
            for f in range(1, nz):
                jf[f] -= dl[f] * res[f - 1] + dr[f] * res[f]
            if order4:
                for f in range(2, nz - 1):
                    jf[f] -= dll[f] * res[f - 2] + drr[f] * res[f + 1]
            cbot, _ = _bottom(c[0], a, pe, gb, tab)
            jf[0] = wb * cbot
            res[0] = cbot
            return it + 1
    return -1


@njit(cache=True)
def _sdirk_step(m, c, xa, dx, heap, U, nz, dz, pe, wf, gc, gb, wb, tab, tol, maxit,
                c1, c2, mn, rhs, g1, aU, jf, dl, dr, sub, dia, sup, res, aux, order4, w4, slope):
    """One SDIRK2 step from flux state m (guess c) at xa over dx.

    Writes stage-1 field c1, end field c2 and the new flux state mn; returns
    (deposit at stage 1, deposit at the end, Newton iterations or -1)."""
    g = GAMMA
    coef = g * dx
    a1 = (1.0 - (xa + g * dx)) if heap else 1.0
    for j in range(nz):
        aU[j] = a1 * U[j]
        rhs[j] = m[j]
        c1[j] = c[j] + coef * slope[j]   # predictor: the last step's dc/dx
    it1 = _stage(c1, rhs, a1, coef, aU, nz, dz, pe, wf, gc, gb, wb, tab, tol, maxit,
                 jf, dl, dr, sub, dia, sup, res, aux, order4, w4)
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
                 jf, dl, dr, sub, dia, sup, res, aux, order4, w4)
    if it2 < 0:
        return 0.0, 0.0, -1
    cb2 = res[0]
    # exact bookkeeping: new flux = rhs + g dx G(c2); summed over j it telescopes
    for j in range(nz):
        mn[j] = rhs[j] - coef * (jf[j + 1] - jf[j])
    return cb1, cb2, max(it1, it2)


@njit(cache=True, inline="always")
def _step_error(c, c1, c2, nz):
    """Step-error indicator and positivity of one SDIRK2 step: ``(err, inside)``.

    ``err`` is the largest departure of the stage value from the linear interpolant of
    the step ends, ~ g (1 - g)/2 dx^2 c_xx, over the whole column; ``inside`` whether
    both fields stay in [0, 1] (SDIRK2 is L-stable but not positivity preserving: a
    step that leaves [0, 1] is too long for a front passing through the layer)."""
    g = GAMMA
    err = 0.0
    inside = True
    for j in range(nz):
        e = abs(c1[j] - (c[j] + g * (c2[j] - c[j])))
        if e > err:
            err = e
        if c1[j] < -1e-7 or c1[j] > 1.0 + 1e-7 or c2[j] < -1e-7 or c2[j] > 1.0 + 1e-7:
            inside = False
    return err, inside


@njit(cache=True, inline="always")
def _accept_step(xo, co, dep, wts, ns, xa, dx, c1, c2, cb1, cb2, m, mn, slope, c, nz):
    """Record an accepted step's two stations (stage point and end) at ``ns``, ``ns + 1``
    with their quadrature weights, and advance the state (flux m, field c, slope dc/dx)."""
    g = GAMMA
    xo[ns] = xa + g * dx
    co[ns, :] = c1
    dep[ns] = cb1
    wts[ns] = (1.0 - g) * dx
    xo[ns + 1] = xa + dx
    co[ns + 1, :] = c2
    dep[ns + 1] = cb2
    wts[ns + 1] = g * dx
    for j in range(nz):
        m[j] = mn[j]
        slope[j] = (c2[j] - c[j]) / dx
        c[j] = c2[j]


@njit(cache=True)
def march(pe, tab, U, dz, wf, gc, gb, wb, heap, c0, xs, tol, maxit, dmax, cap, aux, order4):
    """March from x = xs[0] (c = c0, per cell from the bottom) to xs[-1]; xs gives the largest steps.

    Step control: a step whose stage value departs from the linear
    interpolant of its ends by more than ``dmax`` (anywhere in the column), or
    whose field leaves [0, 1], is shortened (down to 1e-9); the next step
    grows by up to 2x.  The steps in xs are the longest allowed.  With
    ``order4``, a step that leaves [0, 1] three times running is taken with
    the second-order fluxes instead, and so are the next 8 steps.

    Returns (xo, co (n, nz), dep, wts, m_end, n_stations, worst iterations);
    worst = -1 on Newton failure.  Stations: x0, then per step the stage point
    x + g dx (weight (1-g) dx) and the step end (weight g dx).
    """
    nz = U.shape[0]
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
    w4 = np.zeros((5, nz + 1))
    slope = np.zeros(nz)
    a0 = (1.0 - xs[0]) if heap else 1.0
    for j in range(nz):
        c[j] = c0[j]
        m[j] = a0 * U[j] * c0[j]
    xo[0] = xs[0]
    co[0, :] = c
    dep[0] = c0[0]
    wts[0] = 0.0
    ns = 1
    worst = 0
    dxa = xs[1] - xs[0]
    o4 = order4          # fourth-order fluxes for the current step
    n_out = 0            # consecutive rejections for leaving [0, 1]
    n_o2 = 0             # steps left on the second-order fluxes
    for i in range(xs.shape[0] - 1):
        xa = xs[i]
        xb = xs[i + 1]
        while xa < xb:
            dx = min(dxa, xb - xa)
            cb1, cb2, it = _sdirk_step(m, c, xa, dx, heap, U, nz, dz, pe, wf, gc, gb, wb,
                                       tab, tol, maxit, c1, c2, mn, rhs, g1, aU,
                                       jf, dl, dr, sub, dia, sup, res, aux, o4, w4, slope)
            err = 0.0
            inside = True
            if it >= 0:
                err, inside = _step_error(c, c1, c2, nz)
            ok = it >= 0 and err <= dmax and inside
            if not ok and dx > 1e-9 and ns + 2 < cap:
                if it < 0 or not inside:
                    dxa = 0.5 * dx
                    if o4 and not inside:
                        n_out += 1
                        if n_out >= 3:
                            # a front too sharp for the fourth-order correction (it
                            # over/undershoots): monotone second-order fluxes for a while
                            o4 = False
                            n_o2 = 8
                            dxa = 8.0 * dxa
                else:
                    dxa = dx * max(0.2, 0.9 * math.sqrt(dmax / err))
                continue
            if it < 0:
                return xo, co, dep, wts, m, ns, -1
            worst = max(worst, it)
            n_out = 0
            if order4 and not o4:
                n_o2 -= 1
                if n_o2 <= 0:
                    o4 = True
            if ns + 2 > cap:
                return xo, co, dep, wts, m, ns, -2
            _accept_step(xo, co, dep, wts, ns, xa, dx, c1, c2, cb1, cb2, m, mn, slope, c, nz)
            ns += 2
            xa = xa + dx
            if xb - xa < 1e-14 * max(1.0, abs(xb)):
                xa = xb
            grow = 2.0 if err <= 0.0 else min(2.0, 0.9 * math.sqrt(dmax / err))
            if dx == min(dxa, xb - xa + dx) or grow > 1.0:
                dxa = max(dx * max(grow, 0.5), 1e-9)
    return xo, co, dep, wts, m, ns, worst
