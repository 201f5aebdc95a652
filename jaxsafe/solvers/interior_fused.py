"""The interior point's iterations as one fused Pallas (Triton) kernel per solve, for GPUs.

On a GPU the lane-layout kernel of `jaxsafe.solvers.interior` is a `while_loop` whose
every iteration is dozens of small XLA kernels and a device-to-host copy of the loop's
predicate, so an iteration costs its launches whatever the batch (docs/solvers.md). Here
the whole loop runs inside one Triton program per block of `BLOCK` lanes, each lane a
thread: every per-lane quantity is a (BLOCK,) vector, and the lane
layout's arrays are rows of a per-program scratch block in the card's memory (Triton's
register blocks need power-of-two shapes, which (3, H, K) are not, and have no slices or
shifts). Loops over the H points are `fori_loop`s over those rows, loops over the three
components and the K obstacles are unrolled: Triton compiled a fully unrolled kernel
(every point's arithmetic written out) for longer than any user would wait
(docs/solvers.md, "Fused kernel").

The iterate is the lane-layout kernel's, term by term: its start (computed there, in XLA),
its step (derivatives, slack reset, Newton blocks, block Cholesky with the Gauss-Newton
fallback, Mehrotra's two directions, fraction-to-boundary steps), its KKT test and
`problem.iterate`'s freezing of finished lanes. The chain's rows come from the weights of
`jaxsafe.barriers.chain_weights` and the distance's derivatives from
`jaxsafe.geometry.approx_distance_derivatives_by_component`, the functions the lane-layout
kernel calls. Only the order of floating-point sums differs, so the two agree to rounding
(tests/test_interior_fused.py, through Pallas's interpreter on the CPU).

Notation as in `jaxsafe.solvers.interior`: H points y_1..y_H (rows index them 0..H-1),
K obstacles, Hc CBF transitions; the R rows are the chain's (j, k) at j K + k, then, with
bounds, hi - delta and delta - lo at (i, j), i H + j after them.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pltriton

from jaxsafe import geometry

__all__ = ["BLOCK", "Step", "iterate"]

# Lanes per Triton program, a lane per thread of its first warp.
BLOCK = 32
# Warps per program: beyond the first they share the rows' tiles (ROW_TILE > 1).
NUM_WARPS = 1
# The rows' sweeps (slack reset, step lengths, updates, the KKT test's row terms) work on
# tiles of ROW_TILE rows by BLOCK lanes, each per-row array padded to whole tiles
# (`_padded_rows`), the padding masked out of every reduction. With one warp a tile is the
# same work per thread as its rows one by one, plus the tile's layout conversions; rows one
# by one measured fastest, with one warp or four (docs/solvers.md, "Tiles").
ROW_TILE = 1
# Trips of the loops written out per iteration of the compiled loop: ROW_UNROLL tiles per
# trip of the row sweeps (the per-row arrays padded to whole trips), POINT_UNROLL points
# per trip of the sweeps over the H points (their remainder written out after the loop).
# A trip's loads then issue together instead of one trip's after the last's stores; more
# of them lengthen Triton's compile (docs/solvers.md, "Fused kernel").
ROW_UNROLL = 1
POINT_UNROLL = 1
# The lower triangle of a symmetric 3x3 block, row by row.
_TRI = ((0, 0), (1, 0), (1, 1), (2, 0), (2, 1), (2, 2))
_T = {pm: t for t, pm in enumerate(_TRI)}


class Step(NamedTuple):
    """The interior point's step settings and closed forms (`jaxsafe.solvers.interior`
    hands over its own, so that both kernels take one step)."""

    tau: float  # fraction to the boundary
    sigma_max_f32: float  # the largest barrier weight of a chain row in float32
    gauss_newton_iters: int  # cold-start iterations without the Lagrangian curvature
    mu_min: float  # the centring target's floor
    chol3_inv: Callable  # L^{-1} of a symmetric 3x3 block's Cholesky factor


def _total(terms):
    return functools.reduce(jnp.add, terms)


class _Rows:
    """Named per-lane arrays as consecutive rows of a (rows, lanes) block, row-major."""

    def __init__(self, shapes):
        self.offset, self.shape, rows = {}, {}, 0
        for name, shape in shapes:
            self.offset[name], self.shape[name] = rows, shape
            rows += math.prod(shape)
        self.rows = rows

    def index(self, name, *idx):
        """The row of name[idx]; idx may hold traced ints."""
        flat = 0
        for i, n in zip(idx, self.shape[name], strict=True):
            flat = flat * n + i
        return self.offset[name] + flat


def _padded_rows(st):
    """The per-row arrays' length: the R rows rounded up to whole trips of ROW_UNROLL
    tiles of ROW_TILE rows."""
    trip = ROW_TILE * ROW_UNROLL
    return -(-st.num_rows // trip) * trip


def _input_rows(st):
    h, k, r = st.h, st.k, _padded_rows(st)
    bounds = [("lo", (3, h)), ("hi", (3, h))] if st.has_bound else []
    return _Rows(
        [
            ("pbar", (3, h + 1)),
            ("c", (3,)),
            ("wp", ()),
            ("wn", ()),
            ("centers", (3, k)),
            ("radii", (k,)),
            ("semi_axes", (3,)),
            ("d_safe", ()),
            ("tol", ()),
            ("feas_tol", ()),
            *bounds,
            ("y", (3, h)),
            ("s", (r,)),
            ("lam", (r,)),
        ]
    )


def _scratch_rows(st):
    h, k, r = st.h, st.k, _padded_rows(st)
    per_row = ["s", "lam", "g", "s0", "sig", "rp", "v", "ds", "dl", "dsa", "dla"]
    per_point = ["y", "gf", "rhs", "z", "dy"]
    return _Rows(
        [(name, (r,)) for name in per_row]
        + [(name, (3, h)) for name in per_point]
        + [("vals", (h + 1, k)), ("a", (3, h + 1, k)), ("cv", (6, h + 1, k))]
        + [("diag", (6, h)), ("curv", (6, h)), ("linv", (6, h)), ("sub", (9, h)), ("b", (9, h))]
    )


def _output_rows(st):
    return _Rows(
        [
            ("y", (3, st.h)),
            ("s_cbf", (st.hc * st.k,)),
            ("lam_cbf", (st.hc * st.k,)),
            ("viol", ()),
            ("res", ()),
        ]
    )


def _fori(lo, hi, body, init=0, unroll=1):
    """`fori_loop(lo, hi, body, init)`, `unroll` trips written out per compiled trip where
    the bounds are static ints (Pallas's Triton lowering has no `unroll` of its own)."""
    if unroll == 1 or not (isinstance(lo, int) and isinstance(hi, int)):
        return jax.lax.fori_loop(lo, hi, body, init)
    trips, rest = divmod(hi - lo, unroll)

    def trip(t, carry):
        for u in range(unroll):
            carry = body(lo + t * unroll + u, carry)
        return carry

    carry = jax.lax.fori_loop(0, trips, trip, init) if trips else init
    for j in range(hi - rest, hi):
        carry = body(j, carry)
    return carry


def _make_kernel(st, max_iters, step_of, dtype):
    """The Triton kernel body for the static settings `st` (`interior._Static`)."""
    h, k, hc = st.h, st.k, st.hc
    ncbf = hc * k
    nrows = st.num_rows
    num_tiles = _padded_rows(st) // ROW_TILE
    ins, scr, outs = _input_rows(st), _scratch_rows(st), _output_rows(st)
    f32 = dtype == jnp.float32

    def row_cbf(j, q):
        return j * k + q

    def row_hi(i, j):
        return ncbf + i * h + j

    def row_lo(i, j):
        return ncbf + 3 * h + i * h + j

    def kernel(x_ref, n_ref, out_ref, iters_ref, s_ref):
        def xin(name, *idx):
            return x_ref[ins.index(name, *idx), :]

        def get(name, *idx):
            return s_ref[scr.index(name, *idx), :]

        def put(name, idx, value):
            s_ref[scr.index(name, *idx), :] = value

        def tile(c):
            """The rows of tile c, (ROW_TILE, BLOCK) ints."""
            rows = c * ROW_TILE + jnp.arange(ROW_TILE, dtype=jnp.int32)
            return jnp.broadcast_to(rows[:, None], (ROW_TILE, BLOCK))

        def tget(name, c):
            return s_ref[pl.ds(scr.offset[name] + c * ROW_TILE, ROW_TILE), :]

        def tput(name, c, value):
            s_ref[pl.ds(scr.offset[name] + c * ROW_TILE, ROW_TILE), :] = value

        def over_rows(body, init=0):
            """body(c, carry) over the per-row arrays' tiles."""
            return _fori(0, num_tiles, body, init, ROW_UNROLL)

        def over_points(n, body, init=0):
            """body(j, carry) over the points j < n (H, H + 1 or Hc of them)."""
            return _fori(0, n, body, init, POINT_UNROLL)

        def lanes(v):
            """A per-lane (BLOCK,) vector as a row of a tile."""
            return v[None, :]

        limit = jnp.minimum(n_ref[0, :], max_iters)
        warm = n_ref[1, :] > 0
        c = [xin("c", i) for i in range(3)]
        wp, wn = xin("wp"), xin("wn")
        centers = [[xin("centers", i, q) for q in range(k)] for i in range(3)]
        radii = [xin("radii", q) for q in range(k)]
        semi = [xin("semi_axes", i) for i in range(3)]
        d_safe, tol, feas_tol = xin("d_safe"), xin("tol"), xin("feas_tol")
        cbar = (c[0] + c[1] + c[2]) / 3.0
        scale = [c[i] / cbar for i in range(3)]
        zero = jnp.zeros_like(wn)
        true = zero == zero

        def prev(j):
            """The index j - 1, clamped (its value is masked where j = 0)."""
            return jnp.maximum(j - 1, 0)

        def chain_next(j):
            """The CBF transition j + 1, clamped (masked where j + 1 >= Hc)."""
            return jnp.minimum(j + 1, hc - 1)

        def adjoint(row, j):
            """w_now v[j] + w_prev v[j+1] over the chain rows, v[r] = row(r), at point j
            (zero past Hc): the coefficients of a[:, j+1] in J^T v."""
            jc = jnp.minimum(j, hc - 1)
            return [
                jnp.where(j < hc, wn * row(row_cbf(jc, q)), 0.0)
                + jnp.where(j + 1 < hc, wp * row(row_cbf(chain_next(j), q)), 0.0)
                for q in range(k)
            ]

        def delta(name, i, j):
            return get(name, i, j) - jnp.where(j > 0, get(name, i, prev(j)), 0.0)

        def derivatives():
            """Rows g, a = c grad B / cbar and the curvatures c c^T hess B / cbar at y."""

            def point(j, carry):
                pos = [
                    xin("pbar", i, j) + jnp.where(j > 0, c[i] * get("y", i, prev(j)), 0.0)
                    for i in range(3)
                ]
                for q in range(k):
                    v = [centers[i][q] - pos[i] for i in range(3)]
                    d, grad, hess = geometry.approx_distance_derivatives_by_component(
                        v, semi, radii[q]
                    )
                    put("vals", (j, q), d - d_safe)
                    for i in range(3):
                        put("a", (i, j, q), grad[i] * scale[i])
                    if st.curvature:
                        for t, (i, m) in enumerate(_TRI):
                            put("cv", (t, j, q), hess[i][m] * (scale[i] * c[m]))
                return carry

            over_points(h + 1, point)

            def chain(j, carry):
                for q in range(k):
                    now, before = get("vals", j + 1, q), get("vals", j, q)
                    put("g", (row_cbf(j, q),), (wn * now + wp * before) / cbar)
                return carry

            over_points(hc, chain)
            if st.has_bound:

                def box(j, carry):
                    for i in range(3):
                        dv = delta("y", i, j)
                        put("g", (row_hi(i, j),), xin("hi", i, j) - dv)
                        put("g", (row_lo(i, j),), dv - xin("lo", i, j))
                    return carry

                over_points(h, box)

        def test():
            """`interior`'s measures at (y, s, lam), for its test (violation <= feas_tol and
            KKT residual <= tol): the violation and the residual, with the multipliers of
            the rows whose slack is below them."""

            def lam_c(r):
                lv, sv = get("lam", r), get("s", r)
                return jnp.where(lv > sv, lv, 0.0)

            def back(t, carry):
                # J_delta^T lam_c: the reverse cumulative sum of J_y^T lam_c over points.
                j = h - 1 - t
                totals, stat, biggest = list(carry[:3]), carry[3], carry[4]
                w = adjoint(lam_c, j)
                for i in range(3):
                    totals[i] = totals[i] + _total([w[q] * get("a", i, j + 1, q) for q in range(k)])
                    target = totals[i]
                    if st.has_bound:
                        target = jnp.minimum(jnp.maximum(target, xin("lo", i, j)), xin("hi", i, j))
                    dv = delta("y", i, j)
                    stat = jnp.maximum(stat, jnp.abs(dv - target))
                    biggest = jnp.maximum(biggest, jnp.abs(dv))
                return (*totals, stat, biggest)

            _, _, _, stat, biggest = over_points(h, back, (zero,) * 5)

            def rows(c, carry):
                viol, comp = carry
                row, gv, lv, sv = tile(c), tget("g", c), tget("lam", c), tget("s", c)
                cb = lanes(cbar)
                chain = row < ncbf
                excess = jnp.where(row < nrows, jnp.where(chain, -gv * cb, -gv), -jnp.inf)
                lc = jnp.where(lv > sv, lv, 0.0)
                slack = jnp.where(chain, jnp.abs((lc / cb) * (gv * cb)), 0.0)
                return (
                    jnp.maximum(viol, jnp.max(excess, axis=0)),
                    jnp.maximum(comp, jnp.max(slack, axis=0)),
                )

            viol, comp = over_rows(rows, (zero, zero))
            size = 1.0 + biggest
            return viol, jnp.maximum(stat / size, comp / (size * size))

        def reset(c, total):
            """Slack reset, the barrier weights sigma, r_p = g - s; sums s * lam."""
            row, sv, gv, lv = tile(c), tget("s", c), tget("g", c), tget("lam", c)
            s0 = jnp.maximum(sv, gv)
            if f32:
                s0 = jnp.where(row < ncbf, jnp.maximum(s0, lv / step_of.sigma_max_f32), s0)
            tput("s0", c, s0)
            tput("sig", c, lv / s0)
            tput("rp", c, gv - s0)
            return total + jnp.sum(jnp.where(row < nrows, s0 * lv, 0.0), axis=0)

        def blocks(j, carry):
            """Block row j of T + J^T diag(sigma) J and of the curvature sum_k w_jk curv_jk."""
            jc = jnp.minimum(j, hc - 1)
            sig = [jnp.where(j < hc, get("sig", row_cbf(jc, q)), 0.0) for q in range(k)]
            sig_next = [
                jnp.where(j + 1 < hc, get("sig", row_cbf(chain_next(j), q)), 0.0) for q in range(k)
            ]
            weight = [wn * wn * sig[q] + wp * wp * sig_next[q] for q in range(k)]
            a1 = [[get("a", i, j + 1, q) for q in range(k)] for i in range(3)]
            a0 = [[get("a", i, j, q) for q in range(k)] for i in range(3)]
            diag = {
                (i, m): _total([weight[q] * a1[i][q] * a1[m][q] for q in range(k)]) for i, m in _TRI
            }
            sub = {
                (p, m): wn * wp * _total([sig[q] * a1[p][q] * a0[m][q] for q in range(k)])
                for p in range(3)
                for m in range(3)
            }
            jn = jnp.minimum(j + 1, h - 1)
            for i in range(3):
                if st.has_bound:
                    own = 1.0 + get("sig", row_hi(i, j)) + get("sig", row_lo(i, j))
                    nxt = 1.0 + get("sig", row_hi(i, jn)) + get("sig", row_lo(i, jn))
                else:  # vectors: Pallas's Triton lowering mistypes a select of scalars
                    own = nxt = zero + 1.0
                diag[(i, i)] = diag[(i, i)] + own + jnp.where(j + 1 < h, nxt, 0.0)
                sub[(i, i)] = sub[(i, i)] - own
            for t, pm in enumerate(_TRI):
                put("diag", (t, j), diag[pm])
            for p in range(3):
                for m in range(3):
                    put("sub", (3 * p + m, j), sub[(p, m)])
            if st.curvature:
                w = adjoint(functools.partial(get, "lam"), j)
                for t in range(6):
                    put("curv", (t, j), _total([w[q] * get("cv", t, j + 1, q) for q in range(k)]))
            return carry

        def cholesky(use_curvature):
            """The block Cholesky's forward sweep: Linv_j and B_j = sub_j Linv_{j-1}^T;
            carries Linv_{j-1} and whether every Linv so far is finite."""

            def body(j, carry):
                before, finite = carry[:6], carry[6]
                lp = [[before[_T[(p, q)]] for q in range(p + 1)] for p in range(3)]
                d = {pm: get("diag", t, j) for t, pm in enumerate(_TRI)}
                if st.curvature:
                    d = {
                        pm: jnp.where(use_curvature, d[pm] - get("curv", _T[pm], j), d[pm])
                        for pm in _TRI
                    }
                e = [
                    [jnp.where(j > 0, get("sub", 3 * p + m, j), 0.0) for m in range(3)]
                    for p in range(3)
                ]
                b = [
                    [_total([e[p][r] * lp[q][r] for r in range(q + 1)]) for q in range(3)]
                    for p in range(3)
                ]
                m = [
                    [
                        d[(p, q)] - _total([b[p][r] * b[q][r] for r in range(3)])
                        for q in range(p + 1)
                    ]
                    for p in range(3)
                ]
                linv = step_of.chol3_inv(m)
                flat = [linv[p][q] for p, q in _TRI]
                for t in range(6):
                    put("linv", (t, j), flat[t])
                for p in range(3):
                    for q in range(3):
                        put("b", (3 * p + q, j), b[p][q])
                finite = functools.reduce(
                    jnp.logical_and, [finite] + [jnp.isfinite(x) for x in flat]
                )
                return (*flat, finite)

            return body

        def linv_at(j):
            flat = [get("linv", t, j) for t in range(6)]
            return [[flat[_T[(p, q)]] for q in range(p + 1)] for p in range(3)]

        def forward(j, z_prev):
            li = linv_at(j)
            t = [
                get("rhs", p, j) - _total([get("b", 3 * p + q, j) * z_prev[q] for q in range(3)])
                for p in range(3)
            ]
            z = [_total([li[p][q] * t[q] for q in range(p + 1)]) for p in range(3)]
            for p in range(3):
                put("z", (p, j), z[p])
            return tuple(z)

        def backward(t_, x_next):
            j = h - 1 - t_
            li = linv_at(j)
            jn = jnp.minimum(j + 1, h - 1)
            bn = [
                [jnp.where(j + 1 < h, get("b", 3 * q + p, jn), 0.0) for p in range(3)]
                for q in range(3)
            ]
            t = [
                get("z", p, j) - _total([bn[q][p] * x_next[q] for q in range(3)]) for p in range(3)
            ]
            x = [_total([li[q][p] * t[q] for q in range(p, 3)]) for p in range(3)]
            for p in range(3):
                put("dy", (p, j), x[p])
            return tuple(x)

        def direction(corrector, mu):
            """The Newton direction for s lam -> 0 (affine) or mu - ds_a dlam_a (corrector)
            into ds, dl (dsa, dla for the affine one), dy; returns the fraction-to-boundary
            step lengths (primal, dual)."""
            ds_name, dl_name = ("ds", "dl") if corrector else ("dsa", "dla")

            def target_over_s(c):
                if not corrector:
                    return 0.0
                return (lanes(mu) - tget("dsa", c) * tget("dla", c)) / tget("s0", c)

            def rows_v(c, carry):
                tput("v", c, target_over_s(c) - tget("sig", c) * tget("rp", c))
                return carry

            over_rows(rows_v)

            def rhs(j, carry):
                w = adjoint(functools.partial(get, "v"), j)
                jn = jnp.minimum(j + 1, h - 1)
                for i in range(3):
                    val = _total([w[q] * get("a", i, j + 1, q) for q in range(k)])
                    if st.has_bound:
                        own = get("v", row_lo(i, j)) - get("v", row_hi(i, j))
                        nxt = get("v", row_lo(i, jn)) - get("v", row_hi(i, jn))
                        val = val + (own - jnp.where(j + 1 < h, nxt, 0.0))
                    put("rhs", (i, j), val - get("gf", i, j))
                return carry

            over_points(h, rhs)
            over_points(h, forward, (zero,) * 3)
            over_points(h, backward, (zero,) * 3)

            def chain_ds(j, carry):
                for q in range(k):
                    own = _total([get("a", i, j + 1, q) * get("dy", i, j) for i in range(3)])
                    before = _total([get("a", i, j, q) * get("dy", i, prev(j)) for i in range(3)])
                    r = row_cbf(j, q)
                    jd = wn * own + wp * jnp.where(j > 0, before, 0.0)
                    put(ds_name, (r,), jd + get("rp", r))
                return carry

            over_points(hc, chain_ds)
            if st.has_bound:

                def box_ds(j, carry):
                    for i in range(3):
                        dd = delta("dy", i, j)
                        put(ds_name, (row_hi(i, j),), -dd + get("rp", row_hi(i, j)))
                        put(ds_name, (row_lo(i, j),), dd + get("rp", row_lo(i, j)))
                    return carry

                over_points(h, box_ds)

            def rows_dl(c, carry):
                alpha_p, alpha_d = carry
                valid = tile(c) < nrows
                s0, lv, ds = tget("s0", c), tget("lam", c), tget(ds_name, c)
                dl = target_over_s(c) - lv - tget("sig", c) * ds
                tput(dl_name, c, dl)

                def longest(x, dx):
                    down = valid & (dx < 0)
                    ratio = -step_of.tau * x / jnp.where(down, dx, -1.0)
                    return jnp.min(jnp.where(down, ratio, jnp.inf), axis=0)

                return (
                    jnp.minimum(alpha_p, longest(s0, ds)),
                    jnp.minimum(alpha_d, longest(lv, dl)),
                )

            return over_rows(rows_dl, (zero + 1.0, zero + 1.0))

        def step(k_lane):
            """The next iterate's direction from the state's derivatives (in the scratch
            already, from `measure`); returns the step lengths and whether the step is
            finite."""
            mu_now = over_rows(reset, zero) / nrows
            over_points(h, blocks)
            use_curvature = warm | (k_lane >= step_of.gauss_newton_iters)
            start = (zero,) * 6 + (true,)
            finite = over_points(h, cholesky(use_curvature), start)[6]
            if st.curvature:
                # Lanes whose curvature matrix is not positive definite take a Gauss-Newton
                # step; the sweep is repeated only where a lane of the block needs it.
                again = h * (1 - jnp.min(jnp.where(finite, 1, 0)))
                _fori(0, again, cholesky(use_curvature & finite), start)

            def grad_f(j, carry):
                jn = jnp.minimum(j + 1, h - 1)
                for i in range(3):
                    nxt = jnp.where(j + 1 < h, get("y", i, jn) - get("y", i, j), 0.0)
                    put("gf", (i, j), delta("y", i, j) - nxt)
                return carry

            over_points(h, grad_f)
            ap, ad = direction(False, None)

            def affine_mu(c, total):
                s_a = tget("s0", c) + lanes(ap) * tget("dsa", c)
                prod = s_a * (tget("lam", c) + lanes(ad) * tget("dla", c))
                return total + jnp.sum(jnp.where(tile(c) < nrows, prod, 0.0), axis=0)

            mu_aff = over_rows(affine_mu, zero) / nrows
            tiny = jnp.finfo(dtype).tiny
            ratio = jnp.minimum(jnp.maximum(mu_aff / jnp.maximum(mu_now, tiny), 0.0), 1.0)
            mu = jnp.maximum(ratio**3 * mu_now, step_of.mu_min)
            alpha_p, alpha_d = direction(True, mu)

            def rows_finite(c, fin):
                s_new = tget("s0", c) + lanes(alpha_p) * tget("ds", c)
                l_new = tget("lam", c) + lanes(alpha_d) * tget("dl", c)
                ok = (tile(c) >= nrows) | (jnp.isfinite(s_new) & jnp.isfinite(l_new))
                return fin & (jnp.min(jnp.where(ok, 1, 0), axis=0) > 0)

            def points_finite(j, fin):
                for i in range(3):
                    fin = fin & jnp.isfinite(get("y", i, j) + alpha_p * get("dy", i, j))
                return fin

            fin = over_points(h, points_finite, over_rows(rows_finite, true))
            return alpha_p, alpha_d, fin

        def live(carry):
            _, done, k_lane = carry[:3]
            return ~done & (k_lane < limit)

        def measure(carry):
            """The derivatives at the state (into the scratch, for the next step), its
            measures and its test: a running lane that passes stops at its step count.
            A stopped lane's state, measured again, gives the same measures."""
            derivatives()
            viol, res = test()
            passed = (viol <= feas_tol) & (res <= tol) & live(carry)
            iterations, done, k_lane = carry[:3]
            return jnp.where(passed, k_lane, iterations), done | passed, k_lane, viol, res

        def advance(carry):
            # Every live lane has failed the test at its state (`measure`): it moves. The
            # test at the new state comes after the move, so a lane's last (passing) test
            # costs no direction.
            iterations, done, k_lane = carry[:3]
            moved = live(carry)
            alpha_p, alpha_d, fin = step(k_lane)
            write = moved & fin

            def rows_update(c, carry):
                w = lanes(write)
                s_new = tget("s0", c) + lanes(alpha_p) * tget("ds", c)
                tput("s", c, jnp.where(w, s_new, tget("s", c)))
                lam_new = tget("lam", c) + lanes(alpha_d) * tget("dl", c)
                tput("lam", c, jnp.where(w, lam_new, tget("lam", c)))
                return carry

            def points_update(j, c_):
                for i in range(3):
                    y_new = get("y", i, j) + alpha_p * get("dy", i, j)
                    put("y", (i, j), jnp.where(write, y_new, get("y", i, j)))
                return c_

            over_rows(rows_update)
            over_points(h, points_update)
            return measure((iterations, done, jnp.where(moved, k_lane + 1, k_lane)))

        def copy_in(c, carry):
            for name in ("s", "lam"):
                tput(name, c, x_ref[pl.ds(ins.offset[name] + c * ROW_TILE, ROW_TILE), :])
            return carry

        over_rows(copy_in)
        for i in range(3):
            for j in range(h):
                put("y", (i, j), xin("y", i, j))
        zero_i = jnp.zeros_like(limit)
        iterations, _, _, viol, res = jax.lax.while_loop(
            lambda cr: jnp.max(jnp.where(live(cr), 1, 0)) > 0,
            advance,
            measure((limit, zero_i > 0, zero_i, zero, zero)),
        )
        out_ref[outs.index("viol"), :] = viol
        out_ref[outs.index("res"), :] = res
        for i in range(3):
            for j in range(h):
                out_ref[outs.index("y", i, j), :] = get("y", i, j)

        def copy_out(r, c_):
            out_ref[outs.index("s_cbf", r), :] = get("s", r)
            out_ref[outs.index("lam_cbf", r), :] = get("lam", r)
            return c_

        _fori(0, ncbf, copy_out)
        iters_ref[0, :] = iterations

    return kernel


def iterate(st, max_iters, step_of, ch, y, s, lam, limit, interpret=False):
    """`problem.iterate` of the interior point's step from the start (y, s, lam), fused.

    Args:
      st: the kernel's static settings (`interior._Static`); the approximate distance.
      max_iters: the static iteration budget.
      step_of: the interior point's step settings (`Step`).
      ch: the chain (`interior._Chain`), lanes trailing (*L), L = () for one chunk.
      y: (3, H, *L) the start, action units; s, lam: the rows' slacks and multipliers (a
        tuple: the chain's rows (Hc, K, *L), then, with bounds, the hi and lo rows
        (3, H, *L)).
      limit: (*L) int, each lane's iteration bound (at most max_iters).
      interpret: run the kernel in Pallas's interpreter (any backend; for tests).
    Returns:
      y (3, H, *L), the chain rows' slacks and multipliers (Hc, K, *L), the iteration at
      which each lane's test passed ((*L) int; its budget where it never did), and the
      violation and KKT residual at the answer ((*L) each: the kernel's own test's, so
      that no measuring kernels follow it).
    """
    lanes = ch.wp.shape
    dtype = y.dtype
    num = math.prod(lanes)
    padded = -(-num // BLOCK) * BLOCK
    fields = {
        "pbar": ch.pbar, "c": ch.c, "wp": ch.wp, "wn": ch.wn, "centers": ch.centers,
        "radii": ch.radii, "semi_axes": ch.semi_axes, "d_safe": ch.d_safe, "tol": ch.tol,
        "feas_tol": ch.feas_tol, "lo": ch.lo, "hi": ch.hi, "y": y,
    }  # fmt: skip

    def rows(x, shape, as_type=dtype):
        x = jnp.broadcast_to(jnp.asarray(x).astype(as_type), shape + lanes)
        x = x.reshape((math.prod(shape), num))
        return jnp.concatenate([x, jnp.repeat(x[:, :1], padded - num, axis=1)], axis=1)

    ins = _input_rows(st)
    packed = []
    for name, shape in ins.shape.items():
        if name in ("s", "lam"):
            # The padding rows: slack 1, multiplier 0 (masked out of every sweep anyway).
            parts = [rows(p, p.shape[: p.ndim - len(lanes)]) for p in (s if name == "s" else lam)]
            fill = jnp.full((shape[0] - st.num_rows, padded), 1.0 if name == "s" else 0.0, dtype)
            packed.append(jnp.concatenate([*parts, fill]))
        else:
            packed.append(rows(fields[name], shape))
    packed = jnp.concatenate(packed)
    ints = jnp.concatenate([rows(limit, (), jnp.int32), rows(ch.warm, (), jnp.int32)])
    outs, scratch = _output_rows(st), _scratch_rows(st)
    spec = functools.partial(pl.BlockSpec, index_map=lambda i: (0, i))
    out, iterations, _ = pl.pallas_call(
        _make_kernel(st, max_iters, step_of, dtype),
        out_shape=(
            jax.ShapeDtypeStruct((outs.rows, padded), dtype),
            jax.ShapeDtypeStruct((1, padded), jnp.int32),
            jax.ShapeDtypeStruct((scratch.rows, padded), dtype),
        ),
        grid=(padded // BLOCK,),
        in_specs=[spec((ins.rows, BLOCK)), spec((2, BLOCK))],
        out_specs=[spec((outs.rows, BLOCK)), spec((1, BLOCK)), spec((scratch.rows, BLOCK))],
        interpret=interpret,
        compiler_params=pltriton.CompilerParams(num_warps=NUM_WARPS, num_stages=1),
        name="jaxsafe_interior_point",
    )(packed, ints)
    hck = st.hc * st.k

    def unpack(name, shape):
        start = outs.offset[name]
        return out[start : start + math.prod(shape), :num].reshape(shape + lanes)

    return (
        unpack("y", (3, st.h)),
        unpack("s_cbf", (hck,)).reshape((st.hc, st.k) + lanes),
        unpack("lam_cbf", (hck,)).reshape((st.hc, st.k) + lanes),
        iterations[0, :num].reshape(lanes),
        unpack("viol", ()),
        unpack("res", ()),
    )
