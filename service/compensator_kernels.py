"""The compensator's per-call steps as single compiled calls (numba, no fastmath, nogil).

:func:`predict_step` is ``Compensator.predict_lists`` for an LWPR learner (with or without the RLS
residual): normalisation, the learner, the residual, the finiteness test, the output bounds, the
guard's gain and v_des + Δv. :func:`learn_step` is the common case of ``Compensator.learn``: the
label filter, the label, the prequential prediction, the learner's and the residual's updates, the
running error statistics and the guard's update (its axes coupled while compensation ramps in),
with the GIL released throughout.

Both repeat the numpy / Python operations of the Python path element by element, in the same
order, so the results agree bit for bit (tests/test_compensator_kernels.py checks it on streams
with signed zeros and saturated clips). numpy's comparisons are mirrored exactly, ties and NaN
included: ``np.maximum``/``np.minimum`` return the second operand on a tie, ``np.clip`` with array
bounds is minimum(maximum(x, lo), hi) of those, with scalar bounds it keeps x on a tie.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, types

from ffcomp.service.learners import _lwpr_kernels as K
from ffcomp.service.learners import rls as R

# cp: the compensator's constants for one call (built when its model last changed)
(CP_N_AXES, CP_ZERO_RULE, CP_GUARD, CP_RESIDUAL, CP_BETA, CP_Z, CP_CORRELATION, CP_RESPONSE, CP_CHANGE_Z,
 CP_BETA_RECENT, CP_RECENT_Z, CP_LABEL_FILTER, CP_BLOCK, CP_BETA_BLOCK, CP_BETA_RECENT_BLOCK,
 CP_BLOCK_CORRELATION) = range(16)
CP_SCALARS = 16
_ERR_STAT_MAX = 1e150


def cp_offsets(n_in: int, n_axes: int) -> tuple[int, int, int, int, int]:
    """(in_bounds, out_bounds, error_clip, k, total size) offsets into cp."""
    o_ib = CP_SCALARS
    o_ob = o_ib + n_in
    o_ec = o_ob + n_axes
    o_k = o_ec + n_axes
    return o_ib, o_ob, o_ec, o_k, o_k + n_axes


_cp_offsets = njit(cache=True, nogil=True)(cp_offsets)

_SAMPLE = types.Array(types.float64, 1, "A", readonly=True)
_VEC = types.float64[::1]
_MAT = types.float64[:, ::1]
_IVEC = types.int64[::1]

# status codes of both steps
DONE = 0
ZERO = 1  # predict: not compensating (Δv = 0 by the v_des = 0 rule)
NONFINITE = 2  # predict: the model's Δv is not finite (Δv = 0); learn: p is not finite (nothing changed)
REFUSED = 3  # the input has the wrong length or is not finite (nothing changed)
RESIDUAL_REFUSED = 4  # learn: the learner learned, the residual refused the sample (too large)


@njit(cache=True, nogil=True)
def _np_max(a, b):
    if a != a:
        return a
    if b != b:
        return b
    return a if a > b else b


@njit(cache=True, nogil=True)
def _np_min(a, b):
    # exact, signed zeros and NaN included: a tie returns b, a NaN comes back with its sign
    return -_np_max(-a, -b)


@njit(cache=True, nogil=True)
def _clip_scalar_bounds(x, lo, hi):
    m = x if (x >= lo or x != x) else lo
    return m if (m <= hi or m != m) else hi


@njit(cache=True, nogil=True)
def _add_residual(rW, x, slow, p):
    """p = slow + residual(x) (RLS: W·[x; 1])."""
    n_out, m = rW.shape
    for o in range(n_out):
        acc = rW[o, m - 1]
        for j in range(m - 1):
            acc += rW[o, j] * x[j]
        p[o] = slow[o] + acc


@njit(cache=True, nogil=True)
def _model(x, data, ist, fp, rW, residual, y):
    """y = learner(x) (+ residual(x)); False if the learner refuses x."""
    if not K.predict_mean(x, data, ist, fp, y):
        return False
    if residual:
        _add_residual(rW, x, y, y)
    return True


_RECORDS = types.float64[:, :, ::1]
_COUNTERS = types.int64[:, ::1]


@njit(types.int64(_SAMPLE, _RECORDS, _COUNTERS, _VEC, _MAT, _VEC, _VEC, _VEC), cache=True, nogil=True)
def predict_step(state, data, ist, fp, rW, cp, gain, out):
    """out[:n] = Δv, out[n:2n] = v_cmd for a trained compensator (the caller handles min_samples);
    returns DONE, ZERO, NONFINITE (out = zeros, v_des) or REFUSED (nothing written)."""
    n = int(cp[CP_N_AXES])
    n_in = state.shape[0]
    o_ib, o_ob, _, _, size = _cp_offsets(n_in, n)
    if cp.shape[0] != size or out.shape[0] != 2 * n or gain.shape[0] != n or n_in < n:
        return REFUSED
    moving = False
    for i in range(n):
        if state[i] != 0.0:
            moving = True
    if cp[CP_ZERO_RULE] != 0.0 and not moving:
        for i in range(n):
            out[i] = 0.0
            out[n + i] = state[i]
        return ZERO
    x = np.empty(n_in + n)
    for i in range(n_in):
        x[i] = state[i] / cp[o_ib + i]
    y = x[n_in:]
    if not _model(x[:n_in], data, ist, fp, rW, cp[CP_RESIDUAL] != 0.0, y):
        return REFUSED
    total = 0.0
    for i in range(n):
        y[i] = y[i] * cp[o_ob + i]
        total += y[i]
    if not math.isfinite(total):
        for i in range(n):
            out[i] = 0.0
            out[n + i] = state[i]
        return NONFINITE
    guard = cp[CP_GUARD] != 0.0
    for i in range(n):
        b = cp[o_ob + i]
        d = y[i]
        d = b if d > b else (-b if d < -b else d)
        if guard:
            d = d * gain[i]
        out[i] = d
        out[n + i] = state[i] + d
    return DONE


@njit(cache=True, nogil=True)
def _estimate(s_ee, s_ep, s_pp, weight, corr):
    """guard._estimate for one axis: (g*, its standard error, whether there is evidence)."""
    spp = _np_max(s_pp, 1e-300)
    g_star = -s_ep / spp
    resid = _np_max(s_ee - s_ep * s_ep / spp, 0.0)
    dof = weight - 2.0 * corr
    se = np.sqrt(resid / _np_max(dof, 1.0) * corr / spp)
    return g_star, se, s_pp > 0.0 and dof > 0.0


@njit(cache=True, nogil=True)
def _window(s_ee, s_ep, s_pp, weight, blocks, row, i, use_blocks, corr, block_corr):
    """HarmGuard._window for one axis: g* from the samples' sums; with blocks, the standard error
    from the block sums (rows row..row+3 of blocks, a block at least one independent sample),
    evidence where both have it."""
    g_star, se, ok = _estimate(s_ee, s_ep, s_pp, weight, corr)
    if use_blocks:
        _g, se, ok_blocks = _estimate(blocks[row, i], blocks[row + 1, i], blocks[row + 2, i], blocks[row + 3, i],
                                      block_corr)
        ok = ok and ok_blocks
    return g_star, se, ok


@njit(cache=True, nogil=True)
def refresh_gain(s_ee, s_ep, s_pp, weight, recent, blocks, use_blocks, z, recent_z, corr, block_corr, gain):
    """HarmGuard._set_gain from both windows' estimates, element by element."""
    for i in range(s_ee.shape[0]):
        g_star, se, ok = _window(s_ee[i], s_ep[i], s_pp[i], weight[i], blocks, 0, i, use_blocks, corr, block_corr)
        g = _clip_scalar_bounds(_np_min(g_star, 2.0 * (g_star - z * se)), 0.0, 1.0)
        if not ok or not math.isfinite(g):
            g = 0.0
        if recent_z > 0.0:
            r_star, r_se, r_ok = _window(recent[0, i], recent[1, i], recent[2, i], recent[3, i], blocks, 4, i,
                                         use_blocks, corr, block_corr)
            r = _clip_scalar_bounds(_np_min(r_star, 2.0 * (r_star - recent_z * r_se)), 0.0, 1.0)
            if not math.isfinite(r):
                r = 0.0
            if r_ok:
                g = _np_min(g, r)
        gain[i] = g


@njit(cache=True, nogil=True)
def detect_change(s_ee, s_ep, s_pp, weight, recent, blocks, use_blocks, changes, change_z, corr, block_corr):
    """HarmGuard._drop_changed, element by element: an axis whose recent g* left the window's
    keeps only the recent evidence."""
    for i in range(s_ee.shape[0]):
        g_all, se_all, ok_all = _window(s_ee[i], s_ep[i], s_pp[i], weight[i], blocks, 0, i, use_blocks, corr,
                                        block_corr)
        g_new, se_new, ok_new = _window(recent[0, i], recent[1, i], recent[2, i], recent[3, i], blocks, 4, i,
                                        use_blocks, corr, block_corr)
        if ok_all and ok_new and abs(g_new - g_all) > change_z * np.hypot(se_all, se_new):
            changes[i] += 1
            s_ee[i], s_ep[i], s_pp[i], weight[i] = recent[0, i], recent[1, i], recent[2, i], recent[3, i]
            if use_blocks:
                for r in range(4):
                    blocks[r, i] = blocks[4 + r, i]


_LEARN_SIG = types.int64(
    _SAMPLE, _SAMPLE, _SAMPLE,  # state, delta_v applied, v_meas
    _RECORDS, _COUNTERS, _VEC, _VEC,  # LWPR data, ist, fp, ws
    _MAT, _MAT, types.uint64[::1], _VEC, _MAT, _MAT,  # residual RLS: M, W, rng, par, L, scratch
    _VEC, types.float64, types.float64,  # cp, the error statistic's step a, axes coupled (1) or not
    _VEC, _IVEC, _IVEC, _IVEC,  # err_ms, error_clipped, label_clipped, prediction_clipped
    _VEC, _VEC, _VEC, _VEC, _VEC,  # guard: s_ee, s_ep, s_pp, weight, gain
    _MAT, _MAT, _IVEC, _MAT, _MAT,  # guard: realised, recent, changes, block sums, pending block
    _VEC,  # the label filter's output after the last sample
    _VEC, _VEC, _VEC,  # out: label, error, the residual status (out_r[0])
)


@njit(_LEARN_SIG, cache=True, nogil=True)
def learn_step(st, dva, vm, data, ist, fp, ws, rM, rW, rrng, rpar, rL, rscr, cp, a, coupled,
               err_ms, error_clipped, label_clipped, prediction_clipped,
               s_ee, s_ep, s_pp, weight, gain, realised, recent, changes, blocks, pending, dvf, lab, err, out_r):
    """Compensator.learn for a learning (not frozen) compensator whose prediction is finite.
    Returns DONE; NONFINITE or REFUSED with nothing changed; RESIDUAL_REFUSED after the learner
    learned (as the Python path). After DONE the caller counts the sample (n_learned, the
    learners' n_samples, the residual's status left in out_r[0]) and grows the LWPR store when
    the RF count left in out_r[1] has filled it."""
    n = int(cp[CP_N_AXES])
    n_in = st.shape[0]
    o_ib, o_ob, o_ec, o_k, size = _cp_offsets(n_in, n)
    if (cp.shape[0] != size or dva.shape[0] != n or vm.shape[0] != n or lab.shape[0] != n
            or err.shape[0] != n or dvf.shape[0] != n or n_in < n):
        return REFUSED
    for i in range(n_in):
        if not math.isfinite(st[i]):
            return REFUSED
    for i in range(n):
        if not (math.isfinite(dva[i]) and math.isfinite(vm[i])):
            return REFUSED
    residual = cp[CP_RESIDUAL] != 0.0
    filt = cp[CP_LABEL_FILTER]
    buf = np.empty(n_in + 5 * n)
    x = buf[:n_in]
    y = buf[n_in:n_in + n]
    slow = buf[n_in + n:n_in + 2 * n]
    p = buf[n_in + 2 * n:n_in + 3 * n]
    target = buf[n_in + 3 * n:n_in + 4 * n]
    dvc = buf[n_in + 4 * n:]
    # the Δv credited (the label filter), then the label (Compensator.label): array-bound clips
    for i in range(n):
        dvc[i] = dvf[i] + (dva[i] - dvf[i]) / filt if filt > 1.0 else dva[i]
        e = vm[i] - st[i]
        err[i] = e
        ec = cp[o_ec + i]
        ce = _np_min(_np_max(e, -ec), ec)
        lb = dvc[i] - cp[o_k + i] * ce
        ob = cp[o_ob + i]
        lab[i] = _np_min(_np_max(lb, -ob), ob)
    for i in range(n_in):
        x[i] = st[i] / cp[o_ib + i]
    for i in range(n):
        y[i] = lab[i] / cp[o_ob + i]
    if not K.predict_mean(x, data, ist, fp, slow):
        return REFUSED
    if residual:
        _add_residual(rW, x, slow, p)
    else:
        for i in range(n):
            p[i] = slow[i]
    for i in range(n):
        if not math.isfinite(p[i]):
            return NONFINITE
    biggest = K.update(x, y, data, ist, fp, ws)
    if biggest < 0:
        return REFUSED  # not reached: x and y are finite
    out_r[1] = biggest
    if residual:
        for i in range(n):
            target[i] = y[i] - slow[i]
        status = R.update(x, target, rM, rW, rrng, rpar, rL, rscr)
        if status < 0:
            return RESIDUAL_REFUSED
        out_r[0] = status
    if filt > 1.0:  # the sample is taken: keep the filter's output
        for i in range(n):
            dvf[i] = dvc[i]
    # running error statistics (Compensator._track_error)
    for i in range(n):
        e = _clip_scalar_bounds(err[i], -_ERR_STAT_MAX, _ERR_STAT_MAX)
        err_ms[i] = err_ms[i] + a * (e * e - err_ms[i])
        if abs(err[i]) > cp[o_ec + i]:
            error_clipped[i] += 1
        if abs(lab[i]) >= cp[o_ob + i]:
            label_clipped[i] += 1
    if cp[CP_GUARD] != 0.0:
        moving = False
        for i in range(n):
            if st[i] != 0.0:
                moving = True
        active = moving or cp[CP_ZERO_RULE] == 0.0
        beta, z, corr = cp[CP_BETA], cp[CP_Z], cp[CP_CORRELATION]
        response, change_z, beta_recent = cp[CP_RESPONSE], cp[CP_CHANGE_Z], cp[CP_BETA_RECENT]
        block = cp[CP_BLOCK]
        b = beta if active else 1.0
        br = beta_recent if active else 1.0
        on = 1.0 if active else 0.0
        for i in range(n):
            if abs(p[i]) > 1.0:
                prediction_clipped[i] += 1
            ec = cp[o_ec + i]
            ob = cp[o_ob + i]
            e0 = (_np_min(_np_max(err[i], -ec), ec) - dvc[i]) / ob
            pc = _clip_scalar_bounds(p[i], -1.0, 1.0)
            if response > 1.0:  # HarmGuard.observe: the robot realises Δv through a first-order lag
                dvn = dvc[i] / ob
                rate = on / response
                realised[0, i] += rate * (dvn - realised[0, i])
                realised[1, i] += rate * (pc - realised[1, i])
                e0 = e0 + dvn - realised[0, i]
                pc = realised[1, i]
            s_ee[i] = b * s_ee[i] + on * e0 * e0
            s_ep[i] = b * s_ep[i] + on * e0 * pc
            s_pp[i] = b * s_pp[i] + on * pc * pc
            weight[i] = b * weight[i] + on
            recent[0, i] = br * recent[0, i] + on * (e0 * e0)
            recent[1, i] = br * recent[1, i] + on * (e0 * pc)
            recent[2, i] = br * recent[2, i] + on * (pc * pc)
            recent[3, i] = br * recent[3, i] + on * 1.0
            if block > 1.0 and active:  # HarmGuard._gather: a full block's means go into the block sums
                pending[0, i] += e0
                pending[1, i] += pc
                pending[2, i] += 1.0
                if pending[2, i] >= block:
                    me = pending[0, i] / block
                    mp = pending[1, i] / block
                    bb, bbr = cp[CP_BETA_BLOCK], cp[CP_BETA_RECENT_BLOCK]
                    for r, v in ((0, block * (me * me)), (1, block * (me * mp)), (2, block * (mp * mp)),
                                 (3, block * 1.0)):
                        blocks[r, i] = bb * blocks[r, i] + v
                        blocks[4 + r, i] = bbr * blocks[4 + r, i] + v
                    pending[0, i] = 0.0
                    pending[1, i] = 0.0
                    pending[2, i] = 0.0
        block_corr = cp[CP_BLOCK_CORRELATION]
        if change_z > 0.0:
            detect_change(s_ee, s_ep, s_pp, weight, recent, blocks, block > 1.0, changes, change_z, corr, block_corr)
        refresh_gain(s_ee, s_ep, s_pp, weight, recent, blocks, block > 1.0, z, cp[CP_RECENT_Z], corr, block_corr,
                     gain)
        if coupled != 0.0:  # HarmGuard._set_gain: every axis the smallest gain
            m = gain[0]
            for i in range(1, n):
                if gain[i] < m:
                    m = gain[i]
            for i in range(n):
                gain[i] = m
    return DONE
