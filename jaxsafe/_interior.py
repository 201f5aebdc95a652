"""A primal-dual interior-point solver for the single integrator's CBF chain (eq. 11).

With the single-integrator predictor (any per-axis affine normaliser) the positions are
p_j = pbar_j + c * y_j, where y_j = sum_{i<j} delta_i (action units, j = 1..H, y_0 = 0)
and c (3,) the metres per action unit per step on each axis. In y the problem is banded:

  min 1/2 sum_i ||delta_i||^2 = 1/2 y^T (T kron I3) y,   T = tridiag(-1, 2, -1), T_HH = 1
  s.t. ghat_jk(y) = (B_k(p_j) - (1 - gamma) B_k(p_{j-1})) / cbar >= 0     (j = 1..Hc)
       lo <= delta_i = y_{i+1} - y_i <= hi                                (optional)

Every row touches two consecutive points, so the Newton matrix of the barrier problem is
block tridiagonal (3x3 blocks) and costs O(H K) to form, against O(m n^2) for the dense
Gauss-Newton matrix J^T Sigma J of a generic predictor. cbar = mean(c) scales the
constraints to action units (ghat, and its multipliers, are O(1) for the paper's chunks).

Notation (single chunk):
  y       (H, 3)   points' displacement in action units;  delta = y - [0; y[:-1]]
  A       (H+1, K, 3)  c * grad B_k(p_j) / cbar: row jk's gradient is A[j] on y_j and
                   -(1 - gamma) A[j-1] on y_{j-1}
  s, lam  (m,)     slacks and multipliers of the rows (CBF rows, then hi and lo rows)
  mu      ()       barrier parameter, set each iteration; s * lam follows it towards 0

One iteration (a primal-dual Newton step on  grad f - J^T lam = 0,  ghat - s = 0,
s * lam = mu): factor  T + J^T diag(lam / s) J - sum lam grad^2 ghat  once, solve for the
affine direction (mu = 0), set mu = (mu_aff / mu)^3 mean(s * lam) (Mehrotra's centring,
floored at 1e-7 in float32), solve again for the corrected direction, and take the
fraction-to-boundary steps (s, lam > 0; separate primal and dual lengths). The Lagrangian
curvature is kept where the Newton matrix stays positive definite (its Cholesky is
finite) and dropped (a Gauss-Newton step, always positive definite) where not.

Every chunk takes the same iterations, so a batch under `vmap` does not wait for its
slowest member as an active-set method's batch does.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxsafe import barriers

# Fraction to the boundary and the starting complementarity s * lam (action units).
_TAU = 0.995
_MU0 = 1.0
_SLACK_FLOOR = 1.0


class _State(NamedTuple):
    y: jax.Array
    s: jax.Array
    lam: jax.Array
    iterations: jax.Array
    done: jax.Array
    k: jax.Array


def _steps(prob, predictor):
    """c (3,): metres per action unit per step on each axis, from one jvp of the predictor
    (exact for the single integrator with any per-axis affine normaliser)."""
    tangent = jnp.zeros_like(prob.actions).at[0, :3].set(1.0)
    _, dp = jax.jvp(lambda a: predictor(a, prob.p0), (prob.actions,), (tangent,))
    return dp[1] - dp[0]


def _shift_down(x):
    """x_{j-1} at row j, zeros at row 0."""
    return jnp.concatenate([jnp.zeros_like(x[:1]), x[:-1]], axis=0)


def _shift_up(x):
    """x_{j+1} at row j, zeros at the last row."""
    return jnp.concatenate([x[1:], jnp.zeros_like(x[:1])], axis=0)


def _diff(y):
    """delta (H, 3) from y (H, 3)."""
    return y - _shift_down(y)


def _diff_t(v):
    """D^T v: the adjoint of `_diff`."""
    return v - _shift_up(v)


class _Chain(NamedTuple):
    """Everything fixed over the iterations."""

    pbar: jax.Array  # (H+1, 3)
    c: jax.Array  # (3,)
    cbar: jax.Array  # ()
    omg: jax.Array  # () 1 - gamma
    hc: int
    lo: jax.Array  # (H, 3) on delta
    hi: jax.Array


def _positions(ch, y):
    return ch.pbar + jnp.concatenate([jnp.zeros_like(y[:1]), ch.c[None, :] * y], axis=0)


def _rows(ch, prob, y, has_bound):
    """ghat (m,) at y: the Hc*K CBF rows (action units), then hi - delta and delta - lo."""
    values = barriers.barrier_values(_positions(ch, y), prob.obstacles, prob.config)
    return _assemble_rows(ch, values, y, has_bound)


def _assemble_rows(ch, values, y, has_bound):
    g = ((values[1:] - ch.omg * values[:-1])[: ch.hc] / ch.cbar).reshape(-1)
    if has_bound:
        delta = _diff(y)
        g = jnp.concatenate([g, (ch.hi - delta).reshape(-1), (delta - ch.lo).reshape(-1)])
    return g


def _derivatives(ch, prob, y, has_bound):
    """ghat (m,), the scaled gradients A (3, H+1, K) and Hessians (3, 3, H+1, K)."""
    values, grads, hessians = barriers.barrier_derivatives(
        _positions(ch, y), prob.obstacles, prob.config
    )
    c = ch.c
    a = jnp.moveaxis(grads, -1, 0) * (c / ch.cbar)[:, None, None]  # (3, H+1, K)
    curv = (
        jnp.moveaxis(hessians, (-2, -1), (0, 1))
        * (c[:, None] * c[None, :] / ch.cbar)[:, :, None, None]
    )  # (3, 3, H+1, K)
    return _assemble_rows(ch, values, y, has_bound), a, curv


def _pad_rows(ch, v, k):
    """(Hc*K,) -> (H, K), zeros beyond Hc."""
    h = ch.pbar.shape[0] - 1
    v = v.reshape(ch.hc, k)
    return jnp.concatenate([v, jnp.zeros((h - ch.hc, k), v.dtype)], axis=0)


def _chain_adjoint(ch, v):
    """w_jk = v_jk - (1 - gamma) v_{j+1,k}: the coefficient of A[j] in J^T v."""
    return v - ch.omg * _shift_up(v)


def _jt(ch, a, v, k, has_bound):
    """J^T v (H, 3) for v (m,); a (3, H+1, K) the scaled gradients, component first."""
    m = ch.hc * k
    w = _chain_adjoint(ch, _pad_rows(ch, v[:m], k))  # (H, K)
    out = jnp.sum(w[None] * a[:, 1:], axis=2).T
    if has_bound:
        h = out.shape[0]
        v_hi = v[m : m + 3 * h].reshape(h, 3)
        v_lo = v[m + 3 * h :].reshape(h, 3)
        out = out + _diff_t(v_lo - v_hi)
    return out


def _jv(ch, a, dy, k, has_bound):
    """J dy (m,) for dy (H, 3)."""
    q = jnp.sum(a[:, 1:] * dy.T[:, :, None], axis=0)  # (H, K): A[j] . dy_j
    rows = (q - ch.omg * _shift_down(q))[: ch.hc].reshape(-1)
    if has_bound:
        dd = _diff(dy)
        rows = jnp.concatenate([rows, (-dd).reshape(-1), dd.reshape(-1)])
    return rows


# The Newton matrix's 3x3 blocks are handled component by component ((3, 3, H) arrays, and
# nested lists of per-chunk scalars in the factorisation): under vmap every operation is
# then elementwise over (batch, H, K) or (batch,) arrays, which XLA's CPU backend fuses and
# vectorises, where (..., 3, 3) trailing axes ran 5-10x slower (measured, batch 1024).


def _newton_blocks(ch, a, curv, sigma, lam, k, has_bound):
    """Diagonal and sub-diagonal (row j, column j-1; j = 0 unused) blocks of
    T + J^T diag(sigma) J, and the curvature blocks sum_k w_jk curv_jk, each (3, 3, H);
    a (3, H+1, K), curv (3, 3, H+1, K)."""
    h = a.shape[1] - 1
    m = ch.hc * k
    sig = _pad_rows(ch, sigma[:m], k)  # (H, K)
    weight = sig + ch.omg**2 * _shift_up(sig)
    a1 = a[:, 1:]  # A[j] at row j
    a0 = a[:, :-1]  # A[j-1] at row j
    diag = jnp.sum(weight[None, None] * a1[:, None] * a1[None, :], axis=-1)
    sub = -ch.omg * jnp.sum(sig[None, None] * a1[:, None] * a0[None, :], axis=-1)
    # The objective T kron I3, and the bound rows D^T diag(sigma_hi + sigma_lo) D.
    sb = jnp.ones((3, h), a.dtype)
    if has_bound:
        sb = sb + sigma[m : m + 3 * h].reshape(h, 3).T + sigma[m + 3 * h :].reshape(h, 3).T
    eye3 = jnp.eye(3, dtype=a.dtype)[:, :, None]
    diag = diag + eye3 * (sb + _shift_up(sb.T).T)[:, None, :]
    sub = sub - eye3 * sb[:, None, :]
    w = _chain_adjoint(ch, _pad_rows(ch, lam[:m], k))
    curvature = jnp.sum(w[None, None] * curv[:, :, 1:], axis=-1)
    return diag, sub, curvature


def _mmt(x, y):
    """x y^T."""
    return [[sum(x[p][r] * y[q][r] for r in range(3)) for q in range(3)] for p in range(3)]


def _mv(x, v):
    return [sum(x[p][r] * v[r] for r in range(3)) for p in range(3)]


def _mtv(x, v):
    return [sum(x[r][p] * v[r] for r in range(3)) for p in range(3)]


def _chol3_inv(m):
    """L^{-1} for the Cholesky factor L of a symmetric 3x3 m (nested lists), in closed
    form; NaN where m is not positive definite."""
    l00 = jnp.sqrt(m[0][0])
    l10 = m[1][0] / l00
    l20 = m[2][0] / l00
    l11 = jnp.sqrt(m[1][1] - l10 * l10)
    l21 = (m[2][1] - l20 * l10) / l11
    l22 = jnp.sqrt(m[2][2] - l20 * l20 - l21 * l21)
    zero = jnp.zeros_like(l00)
    i00, i11, i22 = 1.0 / l00, 1.0 / l11, 1.0 / l22
    i10 = -l10 * i00 * i11
    i21 = -l21 * i11 * i22
    i20 = (l10 * l21 - l11 * l20) * i00 * i11 * i22
    return [[i00, zero, zero], [i10, i11, zero], [i20, i21, i22]]


def _entries(x):
    """(3, 3) array -> nested lists of its scalars."""
    return [[x[p, q] for q in range(3)] for p in range(3)]


def _array(x):
    return jnp.stack([jnp.stack(row) for row in x])


def _block_cholesky(diag, sub):
    """Block Cholesky of the symmetric block-tridiagonal matrix with diagonal blocks
    diag[:, :, j] and sub-diagonal blocks sub[:, :, j] at (j, j-1): per block j the
    inverse diagonal factor Linv_j and the sub-diagonal factor B_j = sub_j Linv_{j-1}^T,
    each (H, 3, 3). A scan over the blocks, whose body works on per-chunk scalars."""

    def stage(linv_prev, blocks):
        d, e = blocks
        b = _mmt(_entries(e), _entries(linv_prev))
        bbt = _mmt(b, b)
        dd = _entries(d)
        linv = _array(_chol3_inv([[dd[p][q] - bbt[p][q] for q in range(3)] for p in range(3)]))
        return linv, (linv, _array(b))

    sub = sub.at[:, :, 0].set(0.0)
    xs = (jnp.moveaxis(diag, -1, 0), jnp.moveaxis(sub, -1, 0))
    _, (linv, bs) = jax.lax.scan(stage, jnp.zeros_like(diag[:, :, 0]), xs)
    return linv, bs


def _block_solve(factors, rhs):
    """Solves (L L^T) x = rhs (H, 3) with the factors of `_block_cholesky`."""
    linv, bs = factors

    def forward(z_prev, xs):
        li, b, r = xs
        bz = _mv(_entries(b), [z_prev[c] for c in range(3)])
        z = jnp.stack(_mv(_entries(li), [r[c] - bz[c] for c in range(3)]))
        return z, z

    _, z = jax.lax.scan(forward, jnp.zeros_like(rhs[0]), (linv, bs, rhs))
    b_next = jnp.concatenate([bs[1:], jnp.zeros_like(bs[:1])], axis=0)

    def backward(x_next, xs):
        li, b, zj = xs
        bx = _mtv(_entries(b), [x_next[c] for c in range(3)])
        x = jnp.stack(_mtv(_entries(li), [zj[c] - bx[c] for c in range(3)]))
        return x, x

    _, x = jax.lax.scan(backward, jnp.zeros_like(rhs[0]), (linv, b_next, z), reverse=True)
    return x


def _factor(diag, sub, curvature, use_curvature):
    """Factors of the Newton matrix with the Lagrangian curvature, or without it (a
    Gauss-Newton matrix, positive definite) where that is not positive definite."""
    if not use_curvature:
        return _block_cholesky(diag, sub)
    # The test factorisation is held out of derivatives and the kept one is recomputed on
    # the chosen matrix: selecting between two factorisations, one of them NaN, would give
    # NaN derivatives (the unselected branch's cotangent is 0 * NaN) in unrolled mode.
    trial = _block_cholesky(jax.lax.stop_gradient(diag - curvature), jax.lax.stop_gradient(sub))
    ok = jnp.all(jnp.isfinite(trial[0]))
    return _block_cholesky(jnp.where(ok, diag - curvature, diag), sub)


def _max_step(x, dx):
    """Largest alpha <= 1 with x + alpha dx >= (1 - tau) x."""
    ratio = jnp.where(dx < 0, -_TAU * x / jnp.where(dx < 0, dx, -1.0), jnp.inf)
    return jnp.minimum(1.0, jnp.min(ratio, initial=jnp.inf))


def solve(prob, predictor, opts, delta0, lam0, tol, feas_tol, reg, *, box, kkt, iterate):
    """The interior-point method behind `jaxsafe.correct(method="interior")`.

    `box(prob) -> (lo, hi)`, `kkt(delta, lam, g, jt_lam, lo, hi)` and `iterate(step,
    state, opts)` come from `jaxsafe.solvers` (one definition each of the box, the
    convergence test and the early-stopping loop). Returns
    delta (H, 3), the CBF multipliers (m,) for g in metres (zero off the active set), and
    the iteration at which the test first passed.
    """
    del reg
    dtype = delta0.dtype
    lo, hi = box(prob)
    k = prob.obstacles.centers.shape[0]
    h = delta0.shape[0]
    hc = h if opts.mode == "trajectory" else 1
    m = hc * k
    c = _steps(prob, predictor)
    cbar = jnp.mean(c)
    ch = _Chain(
        pbar=predictor(prob.actions, prob.p0),
        c=c,
        cbar=cbar,
        omg=1.0 - prob.config.gamma,
        hc=hc,
        lo=lo,
        hi=hi,
    )
    has_bound = opts.has_bound
    # The floor trades the inactive rows' multipliers (about mu / s, dropped at the end, so
    # they bound the stationarity error) against the active rows' lam / s (about lam^2 / mu,
    # the Newton matrix's conditioning). float32, paper setting: 1e-6 left 3 % of the
    # instances stalled above the KKT tolerance (2.5e-4), 1e-8 1.8 %, 1e-7 0.6 % (at the
    # 30-iteration budget; lam / s then reaches 1e7-1e8, near float32's resolution).
    mu_min = jnp.asarray(1e-10 if dtype == jnp.float64 else 1e-7, dtype)

    def test(y, lam, g, a):
        """The solvers' convergence test at y, with the multipliers of the rows whose
        slack is below their multiplier (the active set of the barrier path)."""
        delta = _diff(y)
        lam_c = lam[:m]
        lam_metres = lam_c / cbar
        # J_delta^T lam = L^T J_y^T lam (L: the cumulative sum, L^T its reverse).
        jt_y = _jt(ch, a, jnp.concatenate([lam_c, jnp.zeros_like(lam[m:])]), k, has_bound)
        jt_delta = jnp.cumsum(jt_y[::-1], axis=0)[::-1]
        viol = jnp.max(jnp.maximum(-g[:m] * cbar, 0.0), initial=0.0)
        if has_bound:
            viol = jnp.maximum(viol, jnp.max(jnp.maximum(-g[m:], 0.0), initial=0.0))
        return (viol <= feas_tol) & (kkt(delta, lam_metres, g[:m] * cbar, jt_delta, lo, hi) <= tol)

    def active(lam, s):
        return jnp.where(lam > s, lam, 0.0)

    def step(st):
        g, a, curv = _derivatives(ch, prob, st.y, has_bound)
        ok = test(st.y, active(st.lam, st.s), g, a)
        # Slack reset: a row the step left more satisfied than its slack says gets it back.
        s0 = jnp.maximum(st.s, g)
        sigma = st.lam / s0
        diag, sub, curvature = _newton_blocks(ch, a, curv, sigma, st.lam, k, has_bound)
        factors = _factor(diag, sub, curvature, opts.curvature)
        grad_f = _diff_t(_diff(st.y))
        r_p = g - s0

        def direction(target):
            """Newton direction for complementarity  s lam -> target (m,)."""
            rhs = -grad_f + _jt(ch, a, target / s0 - sigma * r_p, k, has_bound)
            dy = _block_solve(factors, rhs)
            ds = _jv(ch, a, dy, k, has_bound) + r_p
            dlam = target / s0 - st.lam - sigma * ds
            return dy, ds, dlam

        # Mehrotra predictor-corrector: the affine step (target 0) sets the centring.
        _, ds_a, dlam_a = direction(jnp.zeros_like(s0))
        ap, ad = _max_step(s0, ds_a), _max_step(st.lam, dlam_a)
        mu_now = jnp.mean(s0 * st.lam)
        mu_aff = jnp.mean((s0 + ap * ds_a) * (st.lam + ad * dlam_a))
        centring = jnp.clip(mu_aff / jnp.maximum(mu_now, jnp.finfo(dtype).tiny), 0.0, 1.0) ** 3
        mu = jnp.maximum(centring * mu_now, mu_min)
        dy, ds, dlam = direction(mu - ds_a * dlam_a)
        alpha_p = _max_step(s0, ds)
        alpha_d = _max_step(st.lam, dlam)
        y = st.y + alpha_p * dy
        s = s0 + alpha_p * ds
        lam = st.lam + alpha_d * dlam
        finite = jnp.all(jnp.isfinite(y)) & jnp.all(jnp.isfinite(s)) & jnp.all(jnp.isfinite(lam))
        new = st._replace(
            y=jnp.where(finite, y, st.y),
            s=jnp.where(finite, s, st.s),
            lam=jnp.where(finite, lam, st.lam),
        )
        return new, ok

    y0 = jnp.cumsum(delta0, axis=0)
    g0 = _rows(ch, prob, y0, has_bound)
    # Rows given a multiplier (a warm start, or the cold start's closed form for the most
    # violated row) start near active: slack max(g, 1e-3 lam), so that a solution given as
    # `init` passes the test at once; the others start well inside, s lam = _MU0.
    lam_init = jnp.zeros_like(g0).at[:m].set(lam0 * cbar)
    warm = lam_init > 0
    s0 = jnp.where(warm, jnp.maximum(g0, 1e-3 * lam_init), jnp.maximum(g0, _SLACK_FLOOR))
    lam_start = jnp.where(warm, lam_init, _MU0 / s0)
    state = _State(
        y0,
        s0,
        lam_start,
        jnp.int32(opts.max_iters),
        jnp.asarray(False),
        jnp.int32(0),
    )
    state = iterate(step, state, opts)
    lam = active(state.lam, state.s)[:m] / cbar
    return _diff(state.y), lam, state.iterations
