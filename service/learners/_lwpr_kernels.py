"""Compiled per-sample kernels of :mod:`ffcomp.service.learners.lwpr` (numba, no fastmath, no threads).

The model of one output dimension is a block of receptive-field *records*: ``data[d, k, :]`` is
one flat float64 vector per RF, with the fields at the offsets given by :func:`layout`.  Matrices
are stored column-major (element (i, j) at ``i + j*N``), like the reference library, so that every
sum below runs in the same order as there and the results agree to the last bit where possible.

Every arithmetic expression keeps the reference's evaluation order on purpose (floating point is
not associative); please do not "simplify" them.  fastmath must stay off for the same reason.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, types

# ---------------------------------------------------------------------------------- constants
# Every argument array costs time in numba's dispatcher, so all parameters travel in one float64
# vector `fp`: scalars (switches and counts as exact small floats), then norm_in (N),
# norm_out (M), init_D, init_M, init_alpha (N*N each, column-major).
(FP_W_GEN, FP_W_PRUNE, FP_INIT_LAMBDA, FP_FINAL_LAMBDA, FP_TAU_LAMBDA, FP_INIT_S2,
 FP_ADD_THRESHOLD, FP_PENALTY, FP_META_RATE, FP_CUTOFF, FP_KERNEL, FP_DIAG_ONLY, FP_UPDATE_D,
 FP_META, FP_PRUNE_RULE, FP_MAX_RFS, FP_CAP_POLICY, FP_D_DIAGONAL, FP_N_IN, FP_N_OUT) = range(20)
FP_SCALARS = 20

# The public kernels are compiled once, eagerly, for exactly these argument types: the sample
# vectors x, y as any 1-D float64 array (strided or read-only too), the model's own arrays as
# they are allocated.  A call with anything else raises TypeError (no new specialisation is
# compiled at run time), and the caller then takes its checked path.
_SAMPLE = types.Array(types.float64, 1, "A", readonly=True)
_VEC = types.float64[::1]
_RECORDS = types.float64[:, :, ::1]
_COUNTERS = types.int64[:, ::1]
_SIG_PREDICT_MEAN = types.boolean(_SAMPLE, _RECORDS, _COUNTERS, _VEC, _VEC)
_SIG_PREDICT_CONF = types.boolean(_SAMPLE, _RECORDS, _COUNTERS, _VEC, types.float64[:, ::1])
_SIG_UPDATE = types.int64(_SAMPLE, _SAMPLE, _RECORDS, _COUNTERS, _VEC, _VEC)
KERNEL_GAUSSIAN, KERNEL_BISQUARE = 0, 1
PRUNE_WIDER, PRUNE_NARROWER = 0, 1
CAP_RECYCLE, CAP_STOP = 0, 1

# integer per-output counters `ist[d, :]`; CLOCK counts the updates (RF recency for recycling)
IST_NUM, IST_PRUNED, IST_RECYCLED, IST_REFUSED, IST_CLOCK = range(5)
IST_SIZE = 5


@njit(cache=True, nogil=True)
def fp_offsets(n_in, n_out):
    """(norm_in, norm_out, init_D, init_M, init_alpha, total size) offsets into `fp`."""
    nn = n_in * n_in
    o_ni = FP_SCALARS
    o_no = o_ni + n_in
    o_d = o_no + n_out
    o_m = o_d + nn
    o_a = o_m + nn
    return o_ni, o_no, o_d, o_m, o_a, o_a + nn


# ---------------------------------------------------------------------------------- RF record
#: (name, shape as a function of N) in storage order; projections use R = N slots.
FIELDS: tuple[tuple[str, str], ...] = (
    ("c", "N"), ("D", "NN"), ("M", "NN"), ("alpha", "NN"), ("b", "NN"), ("h", "NN"),
    ("mean_x", "N"), ("var_x", "N"),
    ("U", "NN"), ("P", "NN"), ("SXresYres", "NN"), ("SSXres", "NN"),
    ("beta", "N"), ("SSYres", "N"), ("SSs2", "N"), ("lambda", "N"), ("n_data", "N"),
    ("sum_w", "N"), ("sum_e_cv2", "N"), ("H", "N"), ("r", "N"), ("s", "N"),
    ("beta0", "1"), ("SSp", "1"), ("sum_e2", "1"), ("trustworthy", "1"), ("nReg", "1"),
    ("w", "1"), ("last_used", "1"),
)


@njit(cache=True, nogil=True)
def layout(N):
    """Offsets of every field of an RF record and the record length (order as in FIELDS)."""
    return layout_at(N, 0)


@njit(cache=True, nogil=True)
def layout_at(N, base):
    """The offsets of every field of the RF record that starts at flat index ``base`` of the RF
    store, and (last) the record length.  The kernels address each RF through these offsets into
    the flat store instead of taking an array view per RF (a view costs two reference-count
    updates), so every helper reads ``rec[L[...] + i]`` with ``rec`` the flat store.  The update's
    helpers take the record's base and compute these themselves: passed as a tuple, the offsets
    were thirty arguments per call."""
    NN = N * N
    c = base
    D = c + N
    M = D + NN
    AL = M + NN
    B = AL + NN
    HM = B + NN
    MX = HM + NN
    VX = MX + N
    U = VX + N
    P = U + NN
    SXY = P + NN
    SSX = SXY + NN
    BETA = SSX + NN
    SSY = BETA + N
    SS2 = SSY + N
    LAM = SS2 + N
    ND = LAM + N
    SW = ND + N
    SEC = SW + N
    H = SEC + N
    RR = H + N
    S = RR + N
    BETA0 = S + N
    SSP = BETA0 + 1
    SE2 = SSP + 1
    TRUST = SE2 + 1
    NREG = TRUST + 1
    W = NREG + 1
    LAST = W + 1
    F = LAST + 1 - base
    return (c, D, M, AL, B, HM, MX, VX, U, P, SXY, SSX, BETA, SSY, SS2, LAM, ND, SW, SEC, H,
            RR, S, BETA0, SSP, SE2, TRUST, NREG, W, LAST, F)


def record_length(n_in: int) -> int:
    return int(layout(n_in)[-1])


def field_slices(n_in: int) -> dict[str, tuple[int, int, tuple[int, ...]]]:
    """name -> (start, stop, per-RF shape) for packing records into named state arrays."""
    offs = layout(n_in)
    out = {}
    for (name, kind), start in zip(FIELDS, offs[:-1]):
        size = {"N": n_in, "NN": n_in * n_in, "1": 1}[kind]
        shape = {"N": (n_in,), "NN": (n_in, n_in), "1": ()}[kind]
        out[name] = (int(start), int(start) + size, shape)
    return out


# ---------------------------------------------------------------------------------- helpers
@njit(cache=True, nogil=True)
def _dot(a, ao, b, bo, n):
    """Dot product summed in the reference's order: blocks of four, then the tail backwards.
    (for-range loops: numba optimises them far better than the equivalent while loop)"""
    dp = 0.0
    nb = n - n % 4
    for i in range(0, nb, 4):
        dp += b[bo + i] * a[ao + i]
        dp += b[bo + i + 1] * a[ao + i + 1]
        dp += b[bo + i + 2] * a[ao + i + 2]
        dp += b[bo + i + 3] * a[ao + i + 3]
    for i in range(n - 1, nb - 1, -1):
        dp += b[bo + i] * a[ao + i]
    return dp


@njit(cache=True, nogil=True)
def cholesky_upper(A, N):
    """Upper Cholesky factor R (RᵀR = A), column-major flat, same operation order as the
    reference; returns (ok, R)."""
    R = A.copy()
    if R[0] <= 0.0:
        return False, R
    R00 = math.sqrt(R[0])
    R[0] = R00
    if N > 1:
        R01 = R[N] / R00
        diag = R[1 + N] - R01 * R01
        if diag <= 0.0:
            return False, R
        R[N] = R01
        R[1 + N] = math.sqrt(diag)
        for k in range(2, N):
            Akk = R[k + k * N]
            for i in range(k):
                s = _dot(R, i * N, R, k * N, i)
                R[i + k * N] = (R[i + k * N] - s) / R[i + i * N]
            diag = Akk - _dot(R, k * N, R, k * N, k)
            if diag <= 0.0:
                return False, R
            R[k + k * N] = math.sqrt(diag)
    for j in range(N - 1):
        for i in range(j + 1, N):
            R[i + j * N] = 0.0
    return True, R


@njit(cache=True, nogil=True)
def _distances(rec, base0, F, N, num, xn, xc, d_diagonal, out, o_out, stride):
    """q = (xn − c)ᵀ D (xn − c) of the ``num`` RFs whose records start at base0, base0 + F, …
    into out[o_out + k·stride]; xc is scratch.

    One loop per metric form, chosen once (a per-RF test kept the loop from being compiled
    tightly).  The reference always forms the dense quadratic form.  When D is known to be
    diagonal (diag_only with a diagonal init_D, so off-diagonal entries stay exactly 0) the
    skipped terms are exact zeros, and the O(N) form gives bit-identical results."""
    if d_diagonal:
        for k in range(num):
            b = base0 + k * F
            dist = 0.0
            for j in range(N):
                z = xn[j] - rec[b + j]
                dist += z * (rec[b + N + j + j * N] * z)
            out[o_out + k * stride] = dist
    else:
        for k in range(num):
            b = base0 + k * F
            for i in range(N):
                xc[i] = xn[i] - rec[b + i]
            dist = 0.0
            for j in range(N):
                dist += xc[j] * _dot(rec, b + N + j * N, xc, 0, N)
            out[o_out + k * stride] = dist


@njit(cache=True, nogil=True)
def _weight(dist, kern):
    """(w, dw/dq, d²w/dq²) of an RF at distance q = dist."""
    if kern == KERNEL_GAUSSIAN:
        w = math.exp(-0.5 * dist)
        return w, -0.5 * w, 0.25 * w
    dwdq = 1.0 - 0.25 * dist
    if dwdq < 0.0:
        return 0.0, 0.0, 0.0
    return dwdq * dwdq, -0.5 * dwdq, 0.125


@njit(cache=True, nogil=True)
def _project(rec, o_u, o_p, x, xu, s, nReg, N):
    """PLS projections s of x (already centred) with the RF's U, P; xu is scratch."""
    for i in range(N):
        xu[i] = x[i]
    for j in range(nReg - 1):
        sj = _dot(rec, o_u + j * N, xu, 0, N)
        s[j] = sj
        a = -sj
        for i in range(N):
            xu[i] += a * rec[o_p + j * N + i]
    s[nReg - 1] = _dot(rec, o_u + (nReg - 1) * N, xu, 0, N)


# ---------------------------------------------------------------------------------- RF creation
@njit(cache=True, nogil=True)
def _init_rf(data, d, slot, tmpl, use_tmpl, xn, yn, fp, N, t, o_id, o_im, o_ia):
    L = layout(N)
    c, D, M, AL, B = L[0], L[1], L[2], L[3], L[4]
    U, P, SS2, LAM, ND, SW = L[8], L[9], L[14], L[15], L[16], L[17]
    BETA0, NREG, LAST = L[22], L[26], L[28]
    NN = N * N
    rec = data[d, slot]
    rec[:] = 0.0
    if use_tmpl:
        nReg = int(tmpl[NREG])
        for i in range(NN):
            rec[D + i] = tmpl[D + i]
            rec[M + i] = tmpl[M + i]
            rec[AL + i] = tmpl[AL + i]
        rec[BETA0] = tmpl[BETA0]
    else:
        nReg = 2 if N > 1 else 1
        for i in range(NN):
            rec[D + i] = fp[o_id + i]
            rec[M + i] = fp[o_im + i]
            rec[AL + i] = fp[o_ia + i]
        rec[BETA0] = yn
    for i in range(N):
        rec[c + i] = xn[i]
    init_S2 = fp[FP_INIT_S2]
    init_lambda = fp[FP_INIT_LAMBDA]
    for i in range(nReg):
        rec[SS2 + i] = init_S2
        rec[U + i + i * N] = 1.0
        rec[P + i + i * N] = 1.0
        rec[SW + i] = 1e-10
        rec[ND + i] = 1e-10
        rec[LAM + i] = init_lambda
    for j in range(N):
        for i in range(j + 1):
            rec[B + i + j * N] = math.log(rec[AL + i + j * N] + 1e-10)
    rec[NREG] = nReg
    rec[LAST] = t


# ---------------------------------------------------------------------------------- update parts
@njit(cache=True, nogil=True)
def _update_means(rec, base, xn, yn, w, xmz, N):
    L = layout_at(N, base)
    MX, VX, LAM, SW, BETA0 = L[6], L[7], L[15], L[17], L[22]
    swl = rec[SW] * rec[LAM]
    inv_fac = 1.0 / (swl + w)
    for i in range(N):
        mx = (swl * rec[MX + i] + w * xn[i]) * inv_fac
        rec[MX + i] = mx
        z = xn[i] - mx
        xmz[i] = z
        rec[VX + i] = (swl * rec[VX + i] + w * z * z) * inv_fac
    rec[BETA0] = (swl * rec[BETA0] + w * yn) * inv_fac
    return yn - rec[BETA0]


@njit(cache=True, nogil=True)
def _update_regression(rec, base, x, y, w, N, xres, yres, e_cv, ytarget, xu):
    """PLS statistics update; returns (yp, e_cv_R, e) as the reference does."""
    L = layout_at(N, base)
    U, P, SXY, SSX, BETA, SSY, SS2, LAM = L[8], L[9], L[10], L[11], L[12], L[13], L[14], L[15]
    ND, SW, SEC, S, BETA0, SSP, SE2, TRUST, NREG = (L[16], L[17], L[18], L[21], L[22], L[23],
                                                    L[24], L[25], L[26])
    nReg = int(rec[NREG])
    # residual chain and pre-update projections
    for i in range(N):
        xres[i] = x[i]
    for j in range(nReg - 1):
        sj = _dot(rec, U + j * N, xres, j * N, N)
        rec[S + j] = sj
        for i in range(N):
            xres[i + (j + 1) * N] = xres[i + j * N] - rec[P + i + j * N] * sj
    rec[S + nReg - 1] = _dot(rec, U + (nReg - 1) * N, xres, (nReg - 1) * N, N)

    yres[0] = rec[BETA] * rec[S]
    for i in range(1, nReg):
        yres[i] = rec[BETA + i] * rec[S + i] + yres[i - 1]
    for i in range(nReg):
        rec[SW + i] = rec[SW + i] * rec[LAM + i] + w
        e_cv[i] = y - yres[i]
    ytarget[0] = y
    for i in range(nReg - 1):
        ytarget[i + 1] = e_cv[i]

    ws2_SSs2 = 0.0
    for j in range(nReg):
        jN = j * N
        lam = rec[LAM + j]
        lambda_slow = 0.9 + 0.1 * lam
        wytar = w * ytarget[j]
        unorm = 0.0
        sj = rec[S + j]
        wsj = w * sj
        for i in range(N):
            help_ = rec[SXY + i + jN] * lambda_slow + wytar * xres[i + jN]
            rec[SXY + i + jN] = help_
            unorm += help_ * help_
        if unorm > 1e-24:
            unorm = 1.0 / math.sqrt(unorm)
            for i in range(N):
                rec[U + i + jN] = unorm * rec[SXY + i + jN]
        rec[SS2 + j] = lam * rec[SS2 + j] + sj * wsj
        rec[SSY + j] = lam * rec[SSY + j] + ytarget[j] * wsj
        for i in range(N):
            rec[SSX + i + jN] = lam * rec[SSX + i + jN] + wsj * xres[i + jN]
        inv_SSs2j = 1.0 / rec[SS2 + j]
        rec[BETA + j] = rec[SSY + j] * inv_SSs2j
        for i in range(N):
            rec[P + i + jN] = inv_SSs2j * rec[SSX + i + jN]
        ws2_SSs2 += wsj * wsj * inv_SSs2j
    rec[SSP] = rec[LAM + nReg - 1] * rec[SSP] + ws2_SSs2

    # post-update projections (kept in the RF: the metric update uses them)
    for i in range(N):
        xu[i] = x[i]
    for j in range(nReg - 1):
        sj = _dot(rec, U + j * N, xu, 0, N)
        rec[S + j] = sj
        a = -sj
        for i in range(N):
            xu[i] += a * rec[P + j * N + i]
    rec[S + nReg - 1] = _dot(rec, U + (nReg - 1) * N, xu, 0, N)

    ypred = 0.0
    if rec[ND + nReg - 1] > 2.0 * N:
        for j in range(nReg):
            ypred += rec[BETA + j] * rec[S + j]
        e_cv_R = e_cv[nReg - 1]
    else:
        for j in range(nReg - 1):
            ypred += rec[BETA + j] * rec[S + j]
        # nReg == 1 would read e_cv[-1] in the reference; the value is unused then (no metric
        # update before n_data*(1-lambda) > 0.1), so any finite number will do.
        e_cv_R = e_cv[nReg - 2] if nReg >= 2 else e_cv[0]
    e = y - ypred
    if rec[ND] * (1.0 - rec[LAM]) > 0.1:
        rec[SE2] = rec[SE2] * rec[LAM + nReg - 1] + w * e * e
        for i in range(nReg):
            rec[SEC + i] = rec[SEC + i] * rec[LAM + i] + w * e_cv[i] * e_cv[i]
    yp = ypred + rec[BETA0]
    if rec[ND] > 2.0 * N:
        rec[TRUST] = 1.0
    return yp, e_cv_R, e


@njit(cache=True, nogil=True)
def _dist_derivatives(N, dwdM, dJ2dM, ddwdMdM, ddJ2dMdM, dwdq, ddwdqdq, rec, o_d, o_m, dx,
                      diag_only, penalty, meta):
    penalty += penalty  # only ever used doubled
    if diag_only:
        for n in range(N):
            nn = n + n * N
            aux = 2.0 * rec[o_m + nn]
            dqdM_nn = dx[n] * dx[n] * aux
            dwdM[nn] = dqdM_nn * dwdq
            dJ2dM[nn] = penalty * rec[o_d + nn] * aux
            if meta:
                ddwdMdM[nn] = ddwdqdq * dqdM_nn * dqdM_nn + 2 * dwdq * dx[n] * dx[n]
                ddJ2dMdM[nn] = penalty * (2 * rec[o_d + nn] + aux * aux)
        return
    for n in range(N):
        for m in range(n, N):
            sum_aux = 0.0
            sum_aux1 = 0.0
            dqdM_nm = 0.0
            for i in range(n, N):
                M_ni = rec[o_m + n + i * N]
                dqdM_nm += dx[i] * M_ni
                sum_aux += rec[o_d + i + m * N] * M_ni
                if meta:
                    if i == m:
                        sum_aux1 += 2.0 * M_ni * M_ni
                    else:
                        sum_aux1 += M_ni * M_ni
            off = n + m * N
            if meta:
                dqdM_nm *= 2.0 * dx[m]
                dwdM[off] = dqdM_nm * dwdq
                ddwdMdM[off] = ddwdqdq * dqdM_nm * dqdM_nm + 2 * dwdq * dx[m] * dx[m]
                dJ2dM[off] = 2.0 * penalty * sum_aux
                ddJ2dMdM[off] = 2.0 * penalty * (rec[o_d + m + m * N] + sum_aux1)
            else:
                dwdM[off] = 2.0 * dx[m] * dqdM_nm * dwdq
                dJ2dM[off] = 2.0 * penalty * sum_aux


@njit(cache=True, nogil=True)
def _idbd_step(rec, AL, B, HM, off, meta_rate, transMul, dJdM, ddJdMdM):
    """Incremental delta-bar-delta (Sutton 1992) for one element, with the reference's clips."""
    aux = meta_rate * transMul * dJdM * rec[HM + off]
    if aux > 0.1:
        aux = 0.1
    elif aux < -0.1:
        aux = -0.1
    b = rec[B + off] - aux
    if b > 10.0:
        b = 10.0
    elif b < -10.0:
        b = -10.0
    rec[B + off] = b
    alpha = math.exp(b)
    rec[AL + off] = alpha
    aux = 1.0 - alpha * ddJdMdM * transMul
    if aux < 0.0:
        aux = 0.0
    rec[HM + off] = rec[HM + off] * aux - alpha * transMul * dJdM


@njit(cache=True, nogil=True)
def _update_distance_metric(rec, base, w, dwdq, ddwdqdq, e_cv, e, xn, N, fp, diag_only, meta,
                            derivOk, Ps, Pse, dwdM, dJ2dM, ddwdMdM, ddJ2dMdM, dx):
    L = layout_at(N, base)
    c, D, M, AL, B, HM = L[0], L[1], L[2], L[3], L[4], L[5]
    SS2, LAM, ND, SW, SEC, H, RR, S, SE2, NREG = (L[14], L[15], L[16], L[17], L[18], L[19],
                                                  L[20], L[21], L[24], L[26])
    nR = int(rec[NREG])
    penalty = fp[FP_PENALTY] / N
    lam0 = rec[LAM]
    for i in range(nR):
        derivOk[i] = 1.0 if rec[ND + i] * (1.0 - lam0) > 0.1 else 0.0
    if derivOk[0] == 0.0:
        return
    e2 = e * e
    e_cv2 = e_cv * e_cv
    h = 0.0
    for i in range(nR):
        if derivOk[i] != 0.0:
            h += rec[S + i] * rec[S + i] / rec[SS2 + i]
    h *= w
    W = rec[SW]  # already contains this sample's w
    if nR == 1:
        E = rec[SEC]
    elif rec[ND + nR - 1] > 2 * N:
        E = rec[SEC + nR - 1]
    else:
        E = rec[SEC + nR - 2]
    transMul = rec[SE2] / (E + 1e-10)
    transMul *= transMul
    transMul *= transMul
    if transMul > 1.0:
        transMul = 1.0

    dJ1dw = -E / W + e_cv2
    for i in range(nR):
        if derivOk[i] != 0.0:
            Ps[i] = rec[S + i] / rec[SS2 + i]
            Pse[i] = e * Ps[i]
            dJ1dw -= 2.0 * Pse[i] * rec[H + i] + 2.0 * Ps[i] * Ps[i] * rec[RR + i]
        else:
            Ps[i] = 0.0
            Pse[i] = 0.0
    dJ1dw /= W
    wW = w / W
    for i in range(N):
        dx[i] = xn[i] - rec[c + i]
    _dist_derivatives(N, dwdM, dJ2dM, ddwdMdM, ddJ2dMdM, dwdq, ddwdqdq, rec, D, M, dx,
                      diag_only, penalty, meta)

    ddJ1dwdw = 0.0
    if meta:
        sPse = 0.0
        for i in range(nR):
            sPse += rec[S + i] * Pse[i]
        ddJ1dwdw = 2.0 * (e2 * h / w - e_cv2 / W) + E / (W * W)
        for i in range(nR):
            ddJ1dwdw += 4.0 * (Pse[i] / W + Ps[i] * sPse) * rec[H + i]
        ddJ1dwdw /= W
    meta_rate = fp[FP_META_RATE]

    if diag_only:
        maxM = 0.0
        for j in range(N):
            m = abs(rec[M + j + j * N])
            if m > maxM:
                maxM = m
        for j in range(N):
            off = j + j * N
            dJ2dM[off] = wW * dJ2dM[off] + dwdM[off] * dJ1dw  # dJ2dM now holds dJ/dM
        if meta:
            for j in range(N):
                off = j + j * N
                ddJdMdM = (wW * ddJ2dMdM[off] + ddwdMdM[off] * dJ1dw
                           + dwdM[off] * dwdM[off] * ddJ1dwdw)
                _idbd_step(rec, AL, B, HM, off, meta_rate, transMul, dJ2dM[off], ddJdMdM)
        for j in range(N):
            off = j + j * N
            delta = rec[AL + off] * transMul * dJ2dM[off]
            if delta > 0.1 * maxM:  # signed test, as in the reference
                rec[AL + off] *= 0.5
            else:
                rec[M + off] -= delta
        for j in range(N):
            rec[D + j + j * N] = rec[M + j + j * N] * rec[M + j + j * N]
    else:
        maxM = 0.0
        for j in range(N):
            for i in range(j + 1):
                m = abs(rec[M + i + j * N])
                if m > maxM:
                    maxM = m
        for j in range(N):
            for i in range(j + 1):
                off = i + j * N
                dJ2dM[off] = wW * dJ2dM[off] + dJ1dw * dwdM[off]
        if meta:
            for j in range(N):
                for i in range(j + 1):
                    off = i + j * N
                    dwdM_ij = dwdM[off]
                    ddJdMdM = (wW * ddJ2dMdM[off] + ddwdMdM[off] * dJ1dw
                               + dwdM_ij * dwdM_ij * ddJ1dwdw)
                    _idbd_step(rec, AL, B, HM, off, meta_rate, transMul, dJ2dM[off], ddJdMdM)
        for j in range(N):
            for i in range(j + 1):
                off = i + j * N
                delta = rec[AL + off] * transMul * dJ2dM[off]
                if delta > 0.1 * maxM:
                    rec[AL + off] *= 0.5
                else:
                    rec[M + off] -= delta
        for j in range(N):
            for i in range(j):
                rec[D + i + j * N] = rec[D + j + i * N]
            for i in range(j, N):
                rec[D + i + j * N] = _dot(rec, M + i * N, rec, M + j * N, j + 1)

    for i in range(nR):
        if derivOk[i] != 0.0:
            lam = rec[LAM + i]
            sv = rec[S + i]
            rec[H + i] = lam * rec[H + i] + (w / (1 - h)) * sv * e_cv * transMul
            rec[RR + i] = lam * rec[RR + i] + (w * w * e_cv2 / (1 - h)) * sv * sv * transMul


@njit(cache=True, nogil=True)
def _check_add_projection(rec, base, N, fp):
    L = layout_at(N, base)
    U, P, SS2, LAM, ND, SW, SEC, SSP, NREG = (L[8], L[9], L[14], L[15], L[16], L[17], L[18],
                                              L[23], L[26])
    nReg = int(rec[NREG])
    if nReg >= N:
        return
    mse_n_reg = rec[SEC + nReg - 1] / rec[SW + nReg - 1] + 1e-10
    mse_n_reg_1 = rec[SEC + nReg - 2] / rec[SW + nReg - 2] + 1e-10
    if (mse_n_reg < fp[FP_ADD_THRESHOLD] * mse_n_reg_1
            and rec[ND + nReg - 1] > 0.99 * rec[ND]
            and rec[ND + nReg - 1] * (1.0 - rec[LAM + nReg - 1]) > 0.5):
        # every other statistic of the new direction is still zero (never touched)
        rec[SS2 + nReg] = fp[FP_INIT_S2]
        rec[U + nReg + nReg * N] = 1.0
        rec[P + nReg + nReg * N] = 1.0
        rec[SW + nReg] = 1e-10
        rec[LAM + nReg] = fp[FP_INIT_LAMBDA]
        rec[NREG] = nReg + 1
        rec[SSP] = 0.0


# ---------------------------------------------------------------------------------- update
@njit(cache=True, nogil=True)
def _all_finite(v):
    for i in range(v.shape[0]):
        if not math.isfinite(v[i]):
            return False
    return True


@njit(_SIG_UPDATE, cache=True, nogil=True)
def update(x, y, data, ist, fp, ws):
    """One training sample for every output; ws[:n_out] gets the reference's post-update blend
    (the rest of ws is scratch, see workspace_size).

    Returns the largest RF count over the outputs (the caller grows `data` when it is full),
    or -1 without touching anything if x or y has the wrong length or is not finite.
    """
    N = int(fp[FP_N_IN])
    n_out = int(fp[FP_N_OUT])
    if x.shape[0] != N or y.shape[0] != n_out or not (_all_finite(x) and _all_finite(y)):
        return -1
    yp_out = ws[0:n_out]
    ws = ws[n_out:]
    NN = N * N
    L = layout(N)
    TRUST, D, LAST, F = L[25], L[1], L[28], L[29]
    o_ni, o_no, o_id, o_im, o_ia, _ = fp_offsets(N, n_out)
    kern = int(fp[FP_KERNEL])
    d_diagonal = fp[FP_D_DIAGONAL] != 0.0
    diag_only = fp[FP_DIAG_ONLY] != 0.0
    update_D = fp[FP_UPDATE_D] != 0.0
    meta = fp[FP_META] != 0.0
    prune_rule = int(fp[FP_PRUNE_RULE])
    cap_policy = int(fp[FP_CAP_POLICY])
    w_gen = fp[FP_W_GEN]
    w_prune = fp[FP_W_PRUNE]
    tau = fp[FP_TAU_LAMBDA]
    final_lambda = fp[FP_FINAL_LAMBDA]
    capacity = data.shape[1]
    max_rfs = int(fp[FP_MAX_RFS])

    # workspace views
    xn = ws[0:N]
    xc = ws[N:2 * N]
    xmz = ws[2 * N:3 * N]
    xu = ws[3 * N:4 * N]
    yres = ws[4 * N:5 * N]
    e_cv = ws[5 * N:6 * N]
    ytarget = ws[6 * N:7 * N]
    Ps = ws[7 * N:8 * N]
    Pse = ws[8 * N:9 * N]
    dx = ws[9 * N:10 * N]
    o = 10 * N
    xres = ws[o:o + NN]
    dwdM = ws[o + NN:o + 2 * NN]
    dJ2dM = ws[o + 2 * NN:o + 3 * NN]
    ddwdMdM = ws[o + 3 * NN:o + 4 * NN]
    ddJ2dMdM = ws[o + 4 * NN:o + 5 * NN]
    derivOk = ws[o + 5 * NN:o + 5 * NN + N]  # flags as 0.0 / 1.0
    rec = data.reshape(data.size)  # the flat RF store, addressed through layout_at

    for i in range(N):
        xn[i] = x[i] / fp[o_ni + i]

    biggest = 0
    for d in range(n_out):
        yn = y[d] / fp[o_no + d]
        num = ist[d, IST_NUM]
        ist[d, IST_CLOCK] += 1
        t = ist[d, IST_CLOCK]
        w_max = 0.0
        w_sec = 0.0
        ind_max = -1
        ind_sec = -1
        yp = 0.0
        sum_w = 0.0
        # every RF's distance first, parked in its w field (each is overwritten below)
        base0 = d * capacity * F
        _distances(rec, base0, F, N, num, xn, xc, d_diagonal, rec, base0 + L[27], F)
        for k in range(num):
            b = base0 + k * F
            Lk = layout_at(N, b)
            W, LAST = Lk[27], Lk[28]
            w, dwdq, ddwdqdq = _weight(rec[W], kern)
            if w > w_sec:
                if w > w_max:
                    ind_sec = ind_max
                    w_sec = w_max
                    ind_max = k
                    w_max = w
                else:
                    ind_sec = k
                    w_sec = w
            if w > 0.001:
                rec[W] = w
                ymz = _update_means(rec, b, xn, yn, w, xmz, N)
                yp_n, e_cv_R, e = _update_regression(rec, b, xmz, ymz, w, N, xres, yres, e_cv,
                                                     ytarget, xu)
                if rec[Lk[25]] != 0.0:
                    yp += w * yp_n
                    sum_w += w
                if update_D:
                    _update_distance_metric(rec, b, w, dwdq, ddwdqdq, e_cv_R, e, xn, N, fp,
                                            diag_only, meta, derivOk, Ps, Pse, dwdM, dJ2dM,
                                            ddwdMdM, ddJ2dMdM, dx)
                _check_add_projection(rec, b, N, fp)
                ND_k, LAM_k = Lk[16], Lk[15]
                for i in range(int(rec[Lk[26]])):
                    rec[ND_k + i] = rec[ND_k + i] * rec[LAM_k + i] + 1
                    rec[LAM_k + i] = tau * rec[LAM_k + i] + final_lambda * (1.0 - tau)
                rec[LAST] = t
            else:
                rec[W] = 0.0
        yp_out[d] = (yp / sum_w if sum_w > 0.0 else 0.0) * fp[o_no + d]

        if w_max <= w_gen:
            # receptive-field creation (no pruning check for this sample)
            use_tmpl = w_max > 0.1 * w_gen and data[d, ind_max, TRUST] != 0.0
            slot = -1
            if num < capacity and num < max_rfs:
                slot = num
                ist[d, IST_NUM] = num + 1
            elif num >= max_rfs and cap_policy == CAP_RECYCLE:
                # recycle the least recently updated RF (ties: the lowest index)
                slot = 0
                oldest = data[d, 0, LAST]
                for k in range(1, num):
                    if data[d, k, LAST] < oldest:
                        oldest = data[d, k, LAST]
                        slot = k
                ist[d, IST_RECYCLED] += 1
            else:
                ist[d, IST_REFUSED] += 1
            if slot >= 0:
                if use_tmpl:
                    tmpl = data[d, ind_max].copy()
                else:
                    tmpl = data[d, 0]  # unused
                _init_rf(data, d, slot, tmpl, use_tmpl, xn, yn, fp, N, t, o_id, o_im, o_ia)
        elif w_sec > w_prune:
            tr_max = 0.0
            tr_sec = 0.0
            for i in range(N):
                tr_max += data[d, ind_max, D + i + i * N]
                tr_sec += data[d, ind_sec, D + i + i * N]
            if prune_rule == PRUNE_WIDER:  # reference C library: smaller trace goes
                prune = ind_max if tr_max < tr_sec else ind_sec
            else:  # Matlab version / documentation: larger trace (narrower RF) goes
                prune = ind_max if tr_max > tr_sec else ind_sec
            last = num - 1
            if prune < last:
                data[d, prune, :] = data[d, last, :]
            ist[d, IST_NUM] = last
            ist[d, IST_PRUNED] += 1
        if ist[d, IST_NUM] > biggest:
            biggest = ist[d, IST_NUM]
    return biggest


# ---------------------------------------------------------------------------------- predict
@njit(cache=True, nogil=True)
def _predict(x, data, ist, fp, y, conf, max_w, want_conf):
    N = int(fp[FP_N_IN])
    n_out = int(fp[FP_N_OUT])
    if x.shape[0] != N or y.shape[0] != n_out or not _all_finite(x):
        return False
    cutoff = fp[FP_CUTOFF]
    L = layout(N)
    o_ni, o_no, _, _, _, _ = fp_offsets(N, n_out)
    kern = int(fp[FP_KERNEL])
    d_diagonal = fp[FP_D_DIAGONAL] != 0.0
    num_max = 0
    for d in range(n_out):
        num_max = max(num_max, ist[d, IST_NUM])
    # one allocation (not in the model: predict may run in several threads at once)
    scratch = np.empty(4 * N + num_max)
    xn = scratch[0:N]
    xc = scratch[N:2 * N]
    xu = scratch[2 * N:3 * N]
    s = scratch[3 * N:4 * N]
    rec = data.reshape(data.size)
    capacity = data.shape[1]
    F = L[29]
    for i in range(N):
        xn[i] = x[i] / fp[o_ni + i]
    for d in range(n_out):
        wmax = 0.0
        yn = 0.0
        sum_w = 0.0
        sum_wyy = 0.0
        sum_conf = 0.0
        base0 = d * capacity * F
        num = ist[d, IST_NUM]
        _distances(rec, base0, F, N, num, xn, xc, d_diagonal, scratch, 4 * N, 1)
        for k in range(num):
            Lk = layout_at(N, base0 + k * F)
            c, D, MX, U, P, BETA, SS2, ND, SW, SEC = (Lk[0], Lk[1], Lk[6], Lk[8], Lk[9], Lk[12],
                                                      Lk[14], Lk[16], Lk[17], Lk[18])
            BETA0, SSP, TRUST, NREG = Lk[22], Lk[23], Lk[25], Lk[26]
            w, _dwdq, _dd = _weight(scratch[4 * N + k], kern)
            if w > wmax:
                wmax = w
            if w > cutoff and rec[TRUST] != 0.0:
                yp_n = rec[BETA0]
                nR = int(rec[NREG])
                if rec[ND + nR - 1] <= 2 * N:
                    nR -= 1
                for i in range(N):
                    xc[i] = xn[i] - rec[MX + i]
                _project(rec, U, P, xc, xu, s, nR, N)
                for i in range(nR):
                    yp_n += s[i] * rec[BETA + i]
                if want_conf:
                    sigma2 = 0.0
                    for i in range(nR):
                        sigma2 += s[i] * s[i] / rec[SS2 + i]
                    sigma2 = rec[SEC + nR - 1] / (rec[SW + nR - 1] - rec[SSP]) * (1 + w * sigma2)
                    sum_wyy += w * yp_n * yp_n
                    sum_conf += w * sigma2
                yn += w * yp_n
                sum_w += w
        if sum_w > 0.0:
            sum_wy = yn
            yn /= sum_w
            if want_conf:
                conf[d] = fp[o_no + d] * (math.sqrt(abs(sum_conf + sum_wyy - sum_wy * yn)) / sum_w)
        elif want_conf:
            conf[d] = fp[o_no + d] * 1e20
        if want_conf:
            max_w[d] = wmax
        y[d] = yn * fp[o_no + d]
    return True


@njit(_SIG_PREDICT_MEAN, cache=True, nogil=True)
def predict_mean(x, data, ist, fp, y):
    """Fill y per output, like lwpr_predict without conf; False (nothing written) if x has the
    wrong length or is not finite."""
    return _predict(x, data, ist, fp, y, y, y, False)


@njit(_SIG_PREDICT_CONF, cache=True, nogil=True)
def predict_conf(x, data, ist, fp, out):
    """Fill out[0] = y, out[1] = conf, out[2] = max_w per output, like lwpr_predict with conf
    and max_w; False (nothing written) if x has the wrong length or is not finite."""
    return _predict(x, data, ist, fp, out[0], out[1], out[2], True)


def workspace_size(n_in: int, n_out: int) -> int:
    """update's ws: the returned blend per output, then scratch vectors and matrices."""
    return n_out + 11 * n_in + 5 * n_in * n_in
