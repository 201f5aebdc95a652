"""A primal-dual interior point for the CBF-chain correction of integrator predictors (eq. 10).

With the single-integrator predictor (any per-axis affine normaliser) the positions are
p_j = pbar_j + c * y_j, where y_j = sum_{i<j} delta_i (action units, j = 1..H, y_0 = 0)
and c (3,) the metres per action unit per step on each axis. In y the problem is banded:

  min 1/2 sum_i ||delta_i||^2 = 1/2 y^T (T kron I3) y,   T = tridiag(-1, 2, -1), T_HH = 1
  s.t. ghat_jk(y) = (w_now B_k(p_j) + w_prev B_k(p_{j-1})) / cbar >= 0    (j = 1..Hc)
       lo <= delta_i = y_{i+1} - y_i <= hi                                (optional)

Every row touches two consecutive points, so the Newton matrix of the barrier problem is
block tridiagonal (3x3 blocks) and costs O(H K) to form, against O(m n^2) for the dense
Gauss-Newton matrix J^T Sigma J of a generic predictor. cbar = mean(c) scales the
constraints to action units (ghat, and its multipliers, are O(1) for the paper's chunks).

One iteration (a primal-dual Newton step on  grad f - J^T lam = 0,  ghat - s = 0,
s * lam = mu): factor  T + J^T diag(lam / s) J - sum lam grad^2 ghat  once, solve for the
affine direction (mu = 0), set mu = (mu_aff / mu)^3 mean(s * lam) (Mehrotra's centring,
floored at 1e-8 in float32), solve again for the corrected direction, and take the
fraction-to-boundary steps (s, lam > 0; separate primal and dual lengths). The Lagrangian
curvature is kept where the Newton matrix stays positive definite (its Cholesky is
finite) and dropped (a Gauss-Newton step, always positive definite) where not; a cold
start takes Gauss-Newton steps for its first _GAUSS_NEWTON_ITERS iterations.

Layout. The kernel works on component-first arrays with the batch ("lanes") trailing:
  y, lo, hi   (3, H, *L)        points' displacement, box on delta (action units)
  pbar        (3, H+1, *L)      the uncorrected trajectory, metres
  a           (3, H+1, K, *L)   c * grad B_k(p_j) / cbar: row jk's gradient is a[:, j] on
                                y_j and -(1 - gamma) a[:, j-1] on y_{j-1} (the chain's
                                weights w_now = 1, w_prev = -(1 - gamma), from
                                `jaxsafe.barriers.chain_weights`, scale the two)
  curv        3 x 3 lists of (H+1, K, *L): c c^T hess B_k(p_j) / cbar
  rows        a tuple: CBF rows (Hc, K, *L), then hi - delta and delta - lo (3, H, *L)
and every contraction over a component or an obstacle is an explicit sum of slices,
never a reduction over a short axis. Under `vmap` (forward and implicit modes) a batching
rule moves the batch to the trailing axis and runs the kernel once on the whole batch, so
every operation is elementwise over long contiguous rows: XLA's CPU backend vectorises
that, where vmap's batch-first (B, 3, H, K) arrays with sums over K or 3 ran 10-25x
slower (measured: the Newton blocks at batch 1024, 3.6 us per chunk against 0.14 us).
With lanes () the same code solves one chunk; unrolled differentiation uses that form
under the ordinary vmap (custom batching rules have no derivatives).

Every chunk takes its own iterations (a lane stops at the first iterate that passes the
test and stays frozen), and a batch runs until its slowest lane stops.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp

from jaxsafe import barriers, geometry
from jaxsafe.solvers import problem

__all__ = ["Interior", "solve"]

# Fraction to the boundary and the starting complementarity s * lam (action units).
_TAU = 0.995
_MU0 = 1.0
_SLACK_FLOOR = 1.0
# The largest barrier weight lam / s of a CBF row in a float32 Newton matrix. Near the end
# the active rows' slacks shrink towards mu_min / lam, and once lam / s nears float32's
# resolution the block Cholesky's Schur complements (differences of numbers that large)
# lose every digit: the step is not finite, the lane keeps its iterate, and every later
# step is the same failed step, so the lane sits a little above the KKT tolerance until its
# budget runs out. Flooring those slacks at lam / _SIGMA_MAX_F32 keeps the matrix
# factorable; the residual g - s carries the difference, so Newton still drives the row to
# its boundary. The bound rows only add to the diagonal and keep their exact weights (a
# floor there let an infeasible chunk's iterates leave the box); float64's finer
# resolution leaves its solves as they were (docs/solvers.md).
_SIGMA_MAX_F32 = 1e5
# The first iterations take Gauss-Newton steps (no Lagrangian curvature): with the cold
# start's multipliers the curvature's Newton steps overshoot (iterates 10-1000x the final
# objective on the paper's instances) and settle in another local optimum more often than
# SLSQP from delta = 0 (float32, 1,000 paper instances: 98.8 % within 1.01x of SLSQP's
# objective with the curvature from the start, 99.2 % after 5 Gauss-Newton iterations).
_GAUSS_NEWTON_ITERS = 5


@dataclasses.dataclass(frozen=True)
class Interior:
    """Options of the banded interior point (static; hashable). For predictors that are
    `jaxsafe.dynamics.AffinePredictor`s only.

    Attributes:
      max_iters: Newton iterations. Most chunks stop well before the budget; under vmap
        the lane compaction gathers the ones still running, so a larger budget costs only
        their iterations, and each chunk it finishes is one the fallbacks need not take
        one at a time, at many times the cost (docs/solvers.md).
      curvature: keep the Lagrangian curvature in the Newton matrix where it stays
        positive definite (True), or take Gauss-Newton steps throughout (False).
      kernel: where the iterations run. "xla": the lane-layout kernel of this module, a
        `while_loop` of XLA operations; "pallas": the same iterations fused into one
        Triton kernel per solve (`jaxsafe.solvers.interior_fused`; the approximate distance
        only); on a CPU it runs through Pallas's interpreter, which is slow and meant for
        tests. "auto" (the default): "pallas" on GPUs with the approximate distance,
        "xla" otherwise (docs/solvers.md, "Fused kernel"). Unrolled differentiation runs
        the XLA kernel whatever is asked.
    """

    name: ClassVar[str] = "interior"
    banded: ClassVar[bool] = True
    dense_start: ClassVar[bool] = False
    measures_itself: ClassVar[bool] = True
    model_fallbacks: ClassVar[bool] = False
    max_iters: int = 30
    curvature: bool = True
    kernel: str = "auto"

    def resolved(self, has_bound: bool) -> Interior:
        """These options, complete (no default depends on the problem)."""
        del has_bound
        return self

    def validate(self) -> None:
        problem.check_positive_int("Interior.max_iters", self.max_iters)
        if self.kernel not in _KERNELS:
            raise ValueError(f"Interior.kernel must be one of {_KERNELS}; got {self.kernel!r}")


_KERNELS = ("auto", "xla", "pallas")


def _mu_min(dtype):
    """The floor of the centring target mu (a Python float; `_solve_lanes` says why)."""
    return 1e-10 if dtype == jnp.float64 else 1e-8


def _fused(st, kernel):
    """Whether the iterations run in the fused Pallas kernel (`Interior.kernel`)."""
    if kernel == "auto":
        return jax.default_backend() == "gpu" and st.distance != "exact" and not st.unrolled
    if kernel != "pallas" or st.unrolled:
        return False
    if st.distance == "exact":
        raise ValueError(
            "Interior(kernel='pallas') supports the approximate distance only; use "
            "kernel='xla' (or 'auto') with SafetyConfig(distance='exact')"
        )
    return True


class _State(NamedTuple):
    y: jax.Array
    s: tuple
    lam: tuple
    iterations: jax.Array
    done: jax.Array
    k: jax.Array


class _Static(NamedTuple):
    """The kernel's static settings."""

    h: int
    k: int
    hc: int
    has_bound: bool
    curvature: bool
    distance: str
    unrolled: bool

    @property
    def num_rows(self) -> int:
        """The rows: the chain's Hc K, then with bounds the 3 H hi and 3 H lo rows."""
        return self.hc * self.k + (6 * self.h if self.has_bound else 0)


class _Chain(NamedTuple):
    """Everything fixed over the iterations, lanes trailing."""

    pbar: jax.Array  # (3, H+1, *L) metres
    c: jax.Array  # (3, *L) metres per action unit per step
    cbar: jax.Array  # (*L)
    wp: jax.Array  # (*L) the chain's weight on B_{j-1} (`barriers.chain_weights`)
    wn: jax.Array  # (*L) its weight on B_j
    lo: jax.Array  # (3, H, *L) on delta
    hi: jax.Array
    centers: jax.Array  # (3, K, *L)
    radii: jax.Array  # (K, *L)
    semi_axes: jax.Array  # (3, *L)
    d_safe: jax.Array  # (*L)
    tol: jax.Array  # (*L) the KKT tolerance
    feas_tol: jax.Array  # (*L) metres
    warm: jax.Array  # (*L) bool: started from given multipliers


def _steps(prob, predictor):
    """c (3,): metres per action unit per step on each axis, as the predictor declares
    (`jaxsafe.dynamics.AffinePredictor.step_gains`)."""
    return jnp.asarray(predictor.step_gains(prob.actions), prob.actions.dtype)


def _shift_down(x, axis=0):
    """x_{j-1} at index j along `axis`, zeros at index 0."""
    x = jnp.moveaxis(x, axis, 0)
    out = jnp.concatenate([jnp.zeros_like(x[:1]), x[:-1]], axis=0)
    return jnp.moveaxis(out, 0, axis)


def _shift_up(x, axis=0):
    """x_{j+1} at index j along `axis`, zeros at the last index."""
    x = jnp.moveaxis(x, axis, 0)
    out = jnp.concatenate([x[1:], jnp.zeros_like(x[:1])], axis=0)
    return jnp.moveaxis(out, 0, axis)


def _diff(y):
    """delta (3, H, *L) from y (3, H, *L)."""
    return y - _shift_down(y, 1)


def _diff_t(v):
    """D^T v: the adjoint of `_diff`."""
    return v - _shift_up(v, 1)


def _cumsum(x, reverse=False):
    """Cumulative sum along axis 1 (H) of (3, H, *L), slice by slice (jnp.cumsum lowers to
    a reduce-window that ran several times slower here)."""
    h = x.shape[1]
    order = range(h - 1, -1, -1) if reverse else range(h)
    out = [None] * h
    total = None
    for j in order:
        total = x[:, j] if total is None else total + x[:, j]
        out[j] = total
    return jnp.stack(out, axis=1)


def _ksum(x):
    """Sum over the obstacle axis (axis 1) of (H, K, *L), slice by slice."""
    return functools.reduce(jnp.add, [x[:, i] for i in range(x.shape[1])])


def _lane_reduce(op, x, lanes):
    """op (jnp.min, jnp.max, jnp.sum, jnp.all) over every axis but the trailing lanes."""
    return op(x, axis=tuple(range(x.ndim - len(lanes))))


def _rows_reduce(op, combine, rows, lanes):
    return functools.reduce(combine, [_lane_reduce(op, r, lanes) for r in rows])


def _tmap(f, *trees):
    return tuple(f(*xs) for xs in zip(*trees, strict=True))


def _positions(ch, y):
    """(3, H+1, *L) metres."""
    return ch.pbar + jnp.concatenate([jnp.zeros_like(y[:, :1]), ch.c[:, None] * y], axis=1)


def _barrier_derivatives(ch, st, positions, lanes):
    """Barrier values (H+1, K, *L), gradients (3 lists) and Hessians (3 x 3 lists) of
    (H+1, K, *L) in the positions; closed form for the paper's distance."""
    if st.distance != "exact":
        v = [ch.centers[i][None] - positions[i][:, None] for i in range(3)]
        semi = [ch.semi_axes[i] for i in range(3)]
        d, grad, hess = geometry.approx_distance_derivatives_by_component(v, semi, ch.radii[None])
        return d - ch.d_safe, grad, hess

    def one(p, centers, radii, semi_axes, d_safe):
        config = barriers.SafetyConfig(
            semi_axes=semi_axes, d_safe=d_safe, gamma=jnp.zeros_like(d_safe), distance="exact"
        )
        return barriers.barrier_derivatives(p.T, geometry.Spheres(centers.T, radii), config)

    if lanes:
        one = jax.vmap(one, in_axes=-1, out_axes=-1)
    values, grads, hessians = one(
        positions, ch.centers, ch.radii, ch.semi_axes, ch.d_safe
    )  # (H+1, K, *L), (H+1, K, 3, *L), (H+1, K, 3, 3, *L)
    grad = [grads[:, :, i] for i in range(3)]
    hess = [[hessians[:, :, i, j] for j in range(3)] for i in range(3)]
    return values, grad, hess


def _assemble_rows(ch, st, values, y):
    cbf = (ch.wn * values[1:] + ch.wp * values[:-1])[: st.hc] / ch.cbar
    if not st.has_bound:
        return (cbf,)
    delta = _diff(y)
    return (cbf, ch.hi - delta, delta - ch.lo)


def _derivatives(ch, st, y, lanes, curvature=True):
    """rows, the scaled gradients a (3, H+1, K, *L) and the curvatures' lower triangle (3 x 3
    nested lists; None without `curvature`).

    The results pass an optimisation barrier: without it XLA's CPU backend fuses the
    distance's square roots and divisions into each of the dozens of loops that read a
    gradient or a curvature and recomputes them there (batch 1024, one core: 34.6 against
    27.2 us per solve; again with padded lanes, 35,000-35,800 against 41,600-46,000/s). The
    compiled program keeps no barrier and still recomputes the point-to-centre vectors in
    the loops of the six curvature blocks, but those are cheap; carrying the derivatives in
    the loop state instead (so that they are materialised) was slower (22,000 against
    24,000/s before the lane padding)."""
    values, grad, hess = _barrier_derivatives(ch, st, _positions(ch, y), lanes)
    scale = ch.c / ch.cbar  # (3, *L)
    a = jnp.stack([grad[i] * scale[i] for i in range(3)])
    curv = None
    if curvature:
        curv = [[hess[i][j] * (scale[i] * ch.c[j]) for j in range(i + 1)] for i in range(3)]
    return jax.lax.optimization_barrier((_assemble_rows(ch, st, values, y), a, curv))


def _pad(st, v):
    """CBF rows (Hc, K, *L) -> (H, K, *L), zeros beyond Hc."""
    if st.hc == st.h:
        return v
    return jnp.concatenate([v, jnp.zeros((st.h - st.hc,) + v.shape[1:], v.dtype)], axis=0)


def _chain_adjoint(ch, v):
    """w_jk = w_now v_jk + w_prev v_{j+1,k}: the coefficient of a[:, j] in J^T v."""
    return ch.wn * v + ch.wp * _shift_up(v)


def _jt_cbf(ch, st, a, v_cbf):
    """The CBF rows' part of J^T v, (3, H, *L)."""
    w = _chain_adjoint(ch, _pad(st, v_cbf))
    return jnp.stack([_ksum(w * a[i, 1:]) for i in range(3)])


def _jt(ch, st, a, v):
    """J^T v (3, H, *L) for rows v."""
    out = _jt_cbf(ch, st, a, v[0])
    if st.has_bound:
        out = out + _diff_t(v[2] - v[1])
    return out


def _jv(ch, st, a, dy):
    """J dy, rows, for dy (3, H, *L)."""
    q = sum(a[i, 1:] * dy[i][:, None] for i in range(3))  # (H, K, *L): a[:, j] . dy_j
    cbf = (ch.wn * q + ch.wp * _shift_down(q))[: st.hc]
    if not st.has_bound:
        return (cbf,)
    dd = _diff(dy)
    return (cbf, -dd, dd)


def _newton_blocks(ch, st, a, curv, sigma, lam):
    """Lower triangles of the diagonal blocks and the sub-diagonal blocks (row j, column
    j-1; j = 0 unused) of T + J^T diag(sigma) J, and the lower triangles of the curvature
    blocks sum_k w_jk curv_jk: nested lists of (H, *L)."""
    sig = _pad(st, sigma[0])  # (H, K, *L)
    weight = ch.wn**2 * sig + ch.wp**2 * _shift_up(sig)
    a1 = a[:, 1:]  # a[:, j] at row j
    a0 = a[:, :-1]  # a[:, j-1] at row j
    wa1 = [weight * a1[i] for i in range(3)]
    sa1 = [sig * a1[i] for i in range(3)]
    diag = [[_ksum(wa1[i] * a1[j]) for j in range(i + 1)] for i in range(3)]
    sub = [[ch.wn * ch.wp * _ksum(sa1[i] * a0[j]) for j in range(3)] for i in range(3)]
    # The objective T kron I3, and the bound rows D^T diag(sigma_hi + sigma_lo) D.
    if st.has_bound:
        sb = 1.0 + sigma[1] + sigma[2]  # (3, H, *L)
    else:
        sb = jnp.ones_like(a1[:, :, 0])
    for i in range(3):
        diag[i][i] = diag[i][i] + sb[i] + _shift_up(sb[i])
        sub[i][i] = sub[i][i] - sb[i]
    if curv is None:
        return diag, sub, None
    w = _chain_adjoint(ch, _pad(st, lam[0]))
    curvature = [[_ksum(w * curv[i][j][1:]) for j in range(i + 1)] for i in range(3)]
    return diag, sub, curvature


def _chol3_inv(m):
    """L^{-1} for the Cholesky factor L of a symmetric 3x3 m (lower triangle as nested
    lists), in closed form; lower triangle as nested lists. NaN where m is not positive
    definite."""
    l00 = jnp.sqrt(m[0][0])
    l10 = m[1][0] / l00
    l20 = m[2][0] / l00
    l11 = jnp.sqrt(m[1][1] - l10 * l10)
    l21 = (m[2][1] - l20 * l10) / l11
    l22 = jnp.sqrt(m[2][2] - l20 * l20 - l21 * l21)
    i00, i11, i22 = 1.0 / l00, 1.0 / l11, 1.0 / l22
    i10 = -l10 * i00 * i11
    i21 = -l21 * i11 * i22
    i20 = (l10 * l21 - l11 * l20) * i00 * i11 * i22
    return [[i00], [i10, i11], [i20, i21, i22]]


# On accelerators the block recursions run unrolled: a rolled scan over the H blocks is H
# small kernels per factorisation and solve, and their launches, not their arithmetic, set
# the time there (docs/solvers.md). On the CPU the rolled loop keeps the code small.
UNROLL_ON_ACCELERATORS = True


def _unrolled_blocks():
    return UNROLL_ON_ACCELERATORS and jax.default_backend() != "cpu"


def _block_cholesky(diag, sub):
    """Block Cholesky of the symmetric block-tridiagonal matrix with diagonal blocks diag
    and sub-diagonal blocks sub (row j, column j-1): per block j the inverse diagonal factor
    Linv_j (lower triangle) and the sub-diagonal factor B_j = sub_j Linv_{j-1}^T, nested
    lists of (H, *L). A scan over the blocks whose body works on per-lane scalars."""

    def stage(linv_prev, blocks):
        d, e = blocks
        # b = e Linv_prev^T, with Linv_prev lower triangular.
        b = [
            [sum(e[p][r] * linv_prev[q][r] for r in range(q + 1)) for q in range(3)]
            for p in range(3)
        ]
        m = [
            [d[p][q] - sum(b[p][r] * b[q][r] for r in range(3)) for q in range(p + 1)]
            for p in range(3)
        ]
        linv = _chol3_inv(m)
        return linv, (linv, b)

    sub = [[x.at[0].set(0.0) for x in row] for row in sub]
    zero = jnp.zeros_like(diag[0][0][0])
    init = [[zero] * (p + 1) for p in range(3)]
    _, (linv, bs) = jax.lax.scan(stage, init, (diag, sub), unroll=_unrolled_blocks())
    return linv, bs


def _block_solve(factors, rhs):
    """Solves (L L^T) x = rhs (3, H, *L) with the factors of `_block_cholesky`."""
    linv, bs = factors

    def forward(z_prev, xs):
        li, b, r = xs
        t = [r[p] - sum(b[p][q] * z_prev[q] for q in range(3)) for p in range(3)]
        z = [sum(li[p][q] * t[q] for q in range(p + 1)) for p in range(3)]
        return z, z

    zero = jnp.zeros_like(rhs[0, 0])
    _, z = jax.lax.scan(
        forward, [zero] * 3, (linv, bs, [rhs[i] for i in range(3)]), unroll=_unrolled_blocks()
    )
    b_next = [[_shift_up(x) for x in row] for row in bs]

    def backward(x_next, xs):
        li, b, zj = xs
        t = [zj[p] - sum(b[q][p] * x_next[q] for q in range(3)) for p in range(3)]
        x = [sum(li[q][p] * t[q] for q in range(p, 3)) for p in range(3)]
        return x, x

    _, x = jax.lax.scan(
        backward, [zero] * 3, (linv, b_next, z), reverse=True, unroll=_unrolled_blocks()
    )
    return jnp.stack(x)


def _factor(diag, sub, curvature, use_curvature, lanes, unrolled):
    """Factors of the Newton matrix with the Lagrangian curvature in the lanes where
    `use_curvature` (*L) holds, or without it (a Gauss-Newton matrix, positive definite) in
    the others and in the lanes where the curvature's matrix is not positive definite.
    Without curvature blocks (None), the Gauss-Newton matrix's."""
    if curvature is None:
        return _block_cholesky(diag, sub)
    with_curv = [
        [d - c for d, c in zip(dr, cr, strict=True)] for dr, cr in zip(diag, curvature, strict=True)
    ]

    def finite(linv):
        return functools.reduce(
            jnp.logical_and,
            [_lane_reduce(jnp.all, jnp.isfinite(x), lanes) for row in linv for x in row],
        )

    def chosen(ok):
        return [
            [jnp.where(ok, wc, d) for wc, d in zip(wr, dr, strict=True)]
            for wr, dr in zip(with_curv, diag, strict=True)
        ]

    if unrolled:
        # The test factorisation is held out of derivatives and the kept one is recomputed
        # on the chosen matrix: selecting between two factorisations, one of them NaN, would
        # give NaN derivatives (the unselected branch's cotangent is 0 * NaN) under vmap.
        trial, _ = _block_cholesky(
            jax.lax.stop_gradient(chosen(use_curvature)), jax.lax.stop_gradient(sub)
        )
        return _block_cholesky(chosen(use_curvature & finite(trial)), sub)
    # No derivatives through the iterations: keep the trial factors unless a lane failed
    # (then refactor, Gauss-Newton in the failed lanes only).
    trial = _block_cholesky(chosen(use_curvature), sub)
    ok = finite(trial[0])
    return jax.lax.cond(
        jnp.all(ok), lambda: trial, lambda: _block_cholesky(chosen(use_curvature & ok), sub)
    )


def _max_step(x, dx, lanes):
    """Largest alpha <= 1 with x + alpha dx >= (1 - tau) x, over all rows, per lane."""

    def one(x, dx):
        ratio = jnp.where(dx < 0, -_TAU * x / jnp.where(dx < 0, dx, -1.0), jnp.inf)
        return _lane_reduce(jnp.min, ratio, lanes)

    return jnp.minimum(1.0, functools.reduce(jnp.minimum, _tmap(one, x, dx)))


def _active(lam, s):
    """The multipliers of the rows whose slack is below their multiplier (the barrier
    path's active set), zero elsewhere."""
    return jnp.where(lam > s, lam, 0.0)


def _take_lanes(tree, idx):
    return jax.tree_util.tree_map(lambda x: jnp.take(x, idx, axis=-1), tree)


def _put_lanes(tree, idx, part):
    return jax.tree_util.tree_map(lambda x, p: x.at[..., idx].set(p), tree, part)


# Lane compaction: a batch runs until its slowest lane stops, and on the paper's problem the
# median lane stops after 5-6 iterations but the slowest of 1024 after the whole budget of
# 20 (p90 9, p99 15). So the batch iterates only until at most a fraction _COMPACT_KEEP of
# its lanes are still running; those are gathered into a batch of that size (running lanes
# first), which does the same in turn, down to _COMPACT_MIN_LANES; the last batch runs to
# the end, and each is scattered back into its parent. Every lane's iterates are its own,
# so the answers are those of the plain loop; each stage compiles another copy of the
# iteration, so a quarter rather than a half: as fast, in half the compile time
# (docs/solvers.md). Only for batches of at least 4 * _COMPACT_MIN_LANES lanes, and only on
# the CPU, where an iteration costs in proportion to its lanes: on a GPU an iteration costs
# its kernel launches whatever the lanes, so the stages would save nothing there and their
# copies of the iteration only add compile time (the measurements: docs/solvers.md).
_COMPACT_KEEP = 0.25
_COMPACT_MIN_LANES = 32


def _compaction_sizes(num):
    """The gathered batches' sizes for a batch of `num` lanes, largest first (each a
    `_lane_count`)."""
    sizes = []
    if num < 4 * _COMPACT_MIN_LANES or jax.default_backend() != "cpu":
        return ()
    while num * _COMPACT_KEEP >= _COMPACT_MIN_LANES:
        num = _lane_count(round(num * _COMPACT_KEEP))
        sizes.append(num)
    return tuple(sizes)


# Lane counts on the CPU. XLA's CPU backend ran the kernel about 2x slower with a power of
# two lanes (one core, paper instances: batch 1024 23,800/s, padded to 1,040 lanes 45,500/s;
# batch 8192 21,300/s, as four tiles of 2,064 lanes 43,400/s; the lane counts 1,032-1,088
# all gave 44,000-46,600/s). With 2^k lanes every row of every array starts at the same
# offset modulo 4 KiB, and the loops that read a dozen or more such rows at once (the Newton
# blocks, the distance's derivatives) keep evicting their own cache lines; with an odd
# multiple of 16 lanes the rows stay 64-byte aligned for the vector units but spread over
# the cache sets. Large batches also run in tiles of at most _TILE_LANES lanes, one after
# another, whose arrays stay in the caches (one 8192-lane kernel: 33,800/s padded to 8,208
# lanes). On GPUs neither helps: the whole batch is one kernel of the lanes given.
_LANE_ALIGN = 16
_TILE_LANES = 2048


def _lane_count(num):
    """The smallest odd multiple of _LANE_ALIGN lanes that holds `num` lanes (`num` itself
    up to _LANE_ALIGN)."""
    if num <= _LANE_ALIGN:
        return num
    blocks = -(-num // _LANE_ALIGN)
    return _LANE_ALIGN * (blocks + 1 - blocks % 2)


def _tiling(num):
    """(tiles, lanes per tile) for a batch of `num` chunks on this backend."""
    if jax.default_backend() != "cpu":
        return 1, num
    tiles = -(-num // _TILE_LANES)
    return tiles, _lane_count(-(-num // tiles))


def _cold_multipliers(ch, st, g, a, y):
    """The closed form for a single active row, lam_i = -(g_i - J_i y) / ||J_i||^2 (in
    delta), for the most violated CBF row i and zero elsewhere: (Hc, K, *L), action units.
    In delta the row of point j (1-based) is w_now a_j + w_prev a_{j-1} on
    delta_0..delta_{j-2} and w_now a_j on delta_{j-1}."""
    a1, a0 = a[:, 1:], a[:, :-1]
    chained = sum((ch.wn * a1[i] + ch.wp * a0[i]) ** 2 for i in range(3))
    own = sum((ch.wn * a1[i]) ** 2 for i in range(3))
    before = jnp.arange(st.h, dtype=g.dtype).reshape((st.h,) + (1,) * (a1.ndim - 2))
    norm2 = (before * chained + own)[: st.hc]
    lam = jnp.maximum(-(g - _jv(ch, st, a, y)[0]), 0.0) / jnp.maximum(
        norm2, jnp.finfo(g.dtype).tiny
    )
    flat = g.reshape((-1,) + g.shape[2:])
    rows = jnp.arange(flat.shape[0]).reshape((-1,) + (1,) * (flat.ndim - 1))
    pick = (rows == jnp.argmin(flat, axis=0)).reshape(g.shape)
    return jnp.where(pick, lam, 0.0)


def _kernel(*args):
    """`_solve_lanes`, with per-lane scalars (*L) broadcasting against (..., *L) arrays by
    their trailing axes: the layout's intent, so numpy rank promotion is allowed here even
    where a user (or the tests) set `jax_numpy_rank_promotion="raise"`."""
    with jax.numpy_rank_promotion("allow"):
        return _solve_lanes(*args)


def _solve_lanes(
    st,
    opts,
    pbar,
    c,
    wp,
    wn,
    lo,
    hi,
    centers,
    radii,
    semi_axes,
    d_safe,
    delta0,
    lam0,
    tol,
    feas_tol,
    budget=None,
):
    """The solve on kernel-layout arrays (module docstring), lanes trailing.

    Returns delta (3, H, *L), the CBF multipliers (Hc, K, *L) for g in metres (zero off the
    active set), the iteration (*L) at which the test first passed, and at the answer the
    violation (metres; action units for the bounds) and the KKT residual (*L). All-zero
    multipliers lam0 ask for the cold start (`_cold_multipliers`). `budget` (*L) int, if
    given: each lane's iteration bound, at most opts.max_iters (`problem.iterate`).
    """
    lanes = wp.shape
    dtype = pbar.dtype
    cbar = (c[0] + c[1] + c[2]) / 3.0
    warm = ~_lane_reduce(jnp.all, lam0 == 0, lanes)
    ch = _Chain(
        pbar, c, cbar, wp, wn, lo, hi, centers, radii, semi_axes, d_safe, tol, feas_tol, warm
    )
    num_rows = st.num_rows
    # The floor trades the inactive rows' multipliers (about mu / s, dropped at the end, so
    # they bound the stationarity error) against the active rows' lam / s (about lam^2 / mu,
    # the Newton matrix's conditioning, which _SIGMA_MAX_F32 caps in float32). Too high a
    # floor leaves a row just off its boundary with a multiplier of about mu / s, and
    # dropping it leaves the answer a little above the KKT tolerance however long the
    # solve runs; the float32 floor's measurements: docs/solvers.md ("The executed
    # correction converges").
    mu_min = jnp.asarray(_mu_min(dtype), dtype)

    def make_step(ch):
        """The iteration and the final measures on the chain `ch` (all lanes, or a
        gathered subset of them)."""
        lanes = ch.wp.shape

        def reduce(op, combine, rows):
            return _rows_reduce(op, combine, rows, lanes)

        def measures(y, lam_c, g, a):
            """The violation (metres and action units) and the solvers' KKT residual at y,
            given the multipliers lam_c (Hc, K, *L) of the CBF rows whose slack is below their
            multiplier (the barrier path's active set)."""
            # J_delta^T lam = L^T J_y^T lam (L: the cumulative sum, L^T its reverse).
            jt_y = _jt_cbf(ch, st, a, lam_c)
            jt_delta = _cumsum(jt_y, reverse=True)
            viol = reduce(jnp.max, jnp.maximum, (jnp.maximum(-g[0] * ch.cbar, 0.0),))
            if st.has_bound:
                viol = jnp.maximum(viol, reduce(jnp.max, jnp.maximum, _tmap(jnp.negative, g[1:])))
            res = problem.kkt_from(
                _diff(y), lam_c / ch.cbar, g[0] * ch.cbar, jt_delta, ch.lo, ch.hi, lanes=lanes
            )
            return viol, res

        def test(y, lam_c, g, a):
            viol, res = measures(y, lam_c, g, a)
            return (viol <= ch.feas_tol) & (res <= ch.tol)

        def step(state):
            g, a, curv = _derivatives(ch, st, state.y, lanes, st.curvature)
            ok = test(state.y, _active(state.lam[0], state.s[0]), g, a)
            # Slack reset: a row the step left more satisfied than its slack says gets it back.
            s0 = _tmap(jnp.maximum, state.s, g)
            lam = state.lam
            if dtype == jnp.float32:
                s0 = (jnp.maximum(s0[0], lam[0] / _SIGMA_MAX_F32),) + tuple(s0[1:])
            sigma = _tmap(jnp.divide, lam, s0)
            diag, sub, curvature = _newton_blocks(ch, st, a, curv, sigma, lam)
            use_curvature = ch.warm | (state.k >= _GAUSS_NEWTON_ITERS)
            factors = _factor(diag, sub, curvature, use_curvature, lanes, st.unrolled)
            grad_f = _diff_t(_diff(state.y))
            r_p = _tmap(jnp.subtract, g, s0)

            def direction(target):
                """Newton direction for complementarity  s lam -> target (rows)."""
                v = _tmap(lambda t, s, sg, r: t / s - sg * r, target, s0, sigma, r_p)
                dy = _block_solve(factors, _jt(ch, st, a, v) - grad_f)
                ds = _tmap(jnp.add, _jv(ch, st, a, dy), r_p)
                dlam = _tmap(
                    lambda t, s, lm, sg, d: t / s - lm - sg * d, target, s0, lam, sigma, ds
                )
                return dy, ds, dlam

            # Mehrotra predictor-corrector: the affine step (target 0) sets the centring.
            _, ds_a, dlam_a = direction(_tmap(jnp.zeros_like, s0))
            ap, ad = _max_step(s0, ds_a, lanes), _max_step(lam, dlam_a, lanes)
            mu_now = reduce(jnp.sum, jnp.add, _tmap(jnp.multiply, s0, lam)) / num_rows
            mu_aff = (
                reduce(
                    jnp.sum,
                    jnp.add,
                    _tmap(
                        lambda s, d, lm, dl: (s + ap * d) * (lm + ad * dl), s0, ds_a, lam, dlam_a
                    ),
                )
                / num_rows
            )
            centring = jnp.clip(mu_aff / jnp.maximum(mu_now, jnp.finfo(dtype).tiny), 0.0, 1.0) ** 3
            mu = jnp.maximum(centring * mu_now, mu_min)
            dy, ds, dlam = direction(_tmap(lambda d, dl: mu - d * dl, ds_a, dlam_a))
            alpha_p = _max_step(s0, ds, lanes)
            alpha_d = _max_step(lam, dlam, lanes)
            y = state.y + alpha_p * dy
            s = _tmap(lambda x, d: x + alpha_p * d, s0, ds)
            lam_new = _tmap(lambda x, d: x + alpha_d * d, lam, dlam)
            finite = functools.reduce(
                jnp.logical_and,
                [_lane_reduce(jnp.all, jnp.isfinite(x), lanes) for x in (y, *s, *lam_new)],
            )
            keep = functools.partial(jnp.where, finite)
            new = state._replace(
                y=keep(y, state.y),
                s=_tmap(keep, s, state.s),
                lam=_tmap(keep, lam_new, state.lam),
            )
            return new, ok

        return step, measures

    y0 = _cumsum(delta0)
    g0, a0, _ = _derivatives(ch, st, y0, lanes, curvature=False)
    lam_c = jnp.where(ch.warm, lam0 * cbar, _cold_multipliers(ch, st, g0[0], a0, y0))
    # Rows given a multiplier (a warm start, or the cold start's closed form for the most
    # violated row) start near active: slack max(g, 1e-3 lam), so that a solution given as
    # `init` passes the test at once; the others start well inside, s lam = _MU0.
    lam_init = (lam_c,) + tuple(jnp.zeros_like(x) for x in g0[1:])
    s_init = _tmap(
        lambda gi, li: jnp.where(li > 0, jnp.maximum(gi, 1e-3 * li), jnp.maximum(gi, _SLACK_FLOOR)),
        g0,
        lam_init,
    )
    lam_start = _tmap(lambda li, si: jnp.where(li > 0, li, _MU0 / si), lam_init, s_init)
    state = _State(
        y0,
        s_init,
        lam_start,
        jnp.full(lanes, opts.max_iters, jnp.int32),
        jnp.zeros(lanes, bool),
        jnp.zeros(lanes, jnp.int32),
    )

    def staged(chain, state, limit, sizes):
        """Iterates until at most sizes[0] lanes run, then continues on those alone; each
        lane stops at its own `limit` (*L)."""
        step = make_step(chain)[0]
        if not sizes:
            return problem.iterate(step, state, opts, budget=limit)
        state = problem.iterate(step, state, opts, max_live=sizes[0], budget=limit)
        running = ~state.done & (state.k < limit)
        idx = jnp.argsort(~running, stable=True)[: sizes[0]]
        part = staged(
            _take_lanes(chain, idx), _take_lanes(state, idx), _take_lanes(limit, idx), sizes[1:]
        )
        return _put_lanes(state, idx, part)

    num = lanes[0] if len(lanes) == 1 else 0
    # Every lane's bound: the traced budget where given, clipped to the static one.
    limit = jnp.full(lanes, opts.max_iters, jnp.int32)
    if budget is not None:
        limit = jnp.minimum(jnp.broadcast_to(budget, lanes), limit)
    if _fused(st, opts.method.kernel):
        # Imported here: only this path needs Pallas.
        from jaxsafe.solvers import interior_fused

        step_of = interior_fused.Step(
            _TAU, _SIGMA_MAX_F32, _GAUSS_NEWTON_ITERS, _mu_min(dtype), _chol3_inv
        )
        y, s_cbf, lam_cbf, iterations, viol, res = interior_fused.iterate(
            st,
            opts.max_iters,
            step_of,
            ch,
            state.y,
            state.s,
            state.lam,
            limit,
            interpret=jax.default_backend() != "gpu",
        )
        return _diff(y), _active(lam_cbf, s_cbf) / cbar, iterations, viol, res
    state = staged(ch, state, limit, () if st.unrolled else _compaction_sizes(num))
    y, s_cbf, lam_cbf, iterations = state.y, state.s[0], state.lam[0], state.iterations
    lam_c = _active(lam_cbf, s_cbf)
    g, a, _ = _derivatives(ch, st, y, lanes, curvature=False)
    viol, res = make_step(ch)[1](y, lam_c, g, a)
    return _diff(y), lam_c / cbar, iterations, viol, res


def _lanes_last(fn):
    """`fn` on kernel-layout arrays, with a batching rule that moves vmap's batch axis to
    the trailing lane axis (and back): one kernel call on the whole batch, or on the CPU
    one per tile (`_tiling`), the last tile padded with copies of the batch's first chunk
    (which take that chunk's iterations, so they hold no lane up)."""
    batched_fn = jax.custom_batching.custom_vmap(fn)

    @batched_fn.def_vmap
    def rule(axis_size, in_batched, *args):
        tiles, lanes = _tiling(axis_size)
        pad = tiles * lanes - axis_size

        def tiled(x, batched):
            """(..., tiles, lanes) from x (B, ...) or an unbatched x (...)."""
            if not batched:
                return jnp.broadcast_to(x[..., None, None], x.shape + (tiles, lanes))
            x = jnp.moveaxis(x, 0, -1)
            if pad:
                x = jnp.concatenate([x, jnp.repeat(x[..., :1], pad, axis=-1)], axis=-1)
            return x.reshape(x.shape[:-1] + (tiles, lanes))

        parts = [tiled(x, b) for x, b in zip(args, in_batched, strict=True)]
        if tiles == 1:
            out = fn(*[x[..., 0, :] for x in parts])
        else:
            # Tiles one after another (a scan): the batch's tile axis leads each carried
            # array, so every tile's kernel reads contiguous rows.
            out = jax.lax.map(lambda xs: fn(*xs), [jnp.moveaxis(x, -2, 0) for x in parts])
            out = [jnp.moveaxis(o, 0, -2).reshape(o.shape[1:-1] + (tiles * lanes,)) for o in out]
        return tuple(jnp.moveaxis(o[..., :axis_size], -1, 0) for o in out), tuple(True for _ in out)

    return batched_fn


def solve(prob, predictor, opts, delta0, lam0, tol, feas_tol, reg, budget=None):
    """The interior-point method behind `jaxsafe.correct(method="interior")`.

    Returns delta (H, 3), the CBF multipliers (m,) for g in metres (zero off the active
    set), the iteration at which the test first passed, and the violation and KKT residual
    at the answer. All-zero `lam0` asks for the cold start. `budget`: a traced int
    iteration bound, at most `opts.max_iters` (one program for every budget).
    """
    del reg
    dtype = delta0.dtype
    lo, hi = problem.box(prob)
    k = prob.obstacles.centers.shape[0]
    h = delta0.shape[0]
    hc = h if opts.mode == "trajectory" else 1
    config = prob.config
    st = _Static(
        h, k, hc, opts.has_bound, opts.method.curvature, config.distance, opts.diff == "unrolled"
    )
    w_prev, w_now = barriers.chain_weights(jnp.asarray(config.gamma, dtype))
    arrays = (
        predictor(prob.actions, prob.p0).T,
        _steps(prob, predictor),
        w_prev,
        w_now,
        lo.T,
        hi.T,
        prob.obstacles.centers.T,
        prob.obstacles.radii,
        jnp.asarray(config.semi_axes, dtype),
        jnp.asarray(config.d_safe, dtype),
        delta0.T,
        lam0.reshape(hc, k),
        jnp.asarray(tol, dtype),
        jnp.asarray(feas_tol, dtype),
    )
    if budget is not None:
        arrays = arrays + (jnp.asarray(budget, jnp.int32),)
    run = functools.partial(_kernel, st, opts)
    if opts.diff != "unrolled":
        run = _lanes_last(run)
    delta, lam, iterations, viol, res = run(*arrays)
    return delta.T, lam.reshape(-1), iterations, viol, res
