"""The counterexample search over a box of states: dense sampling, projection onto each boundary, descent.

All of it runs in scaled coordinates ``s ∈ [0, 1]ⁿ`` (``x = low + s·(high − low)``), so metres and metres per
second weigh the same, and vmapped over many states at once:

1. **dense sampling**: ``samples`` states uniform in the box (seeded);
2. **projection onto each target's boundary**: from up to ``boundary_starts`` of them, Gauss–Newton steps on
   the residuals "target value in ``[0, band]``, every member value ``≥ 0``" (minimum-norm steps, at most
   0.2 of the box each), which lands on the part of the boundary the filter must handle;
3. **descent on the margin** from the ``ascent_starts`` states of least margin found so far, per target:
   normalised gradient steps on the margin (gradient ascent on the violation), each followed by two
   projection steps back onto the band; the best member state along the way is kept.

Every state found is classified the same way: a *member* (every member value finite and ``≥ 0``) whose margin
is below ``−tol·(1 + scale)`` is a counterexample, as is a member whose margin is not finite (fail closed).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

import rta_service._x64  # noqa: F401

MAX_STEP = 0.2  # largest projection step, as a fraction of the box
PROJECTION_ITERS = 12


@dataclass
class Evaluated:
    """States (rows, input coordinates) with their margins, scales, boundary and member values (numpy)."""

    x: np.ndarray
    margin: np.ndarray  # (S, K)
    scale: np.ndarray  # (S, K)
    boundary: np.ndarray  # (S, K)
    members: np.ndarray  # (S, M)
    found_by: np.ndarray  # (S,) str

    @staticmethod
    def concat(parts):
        return Evaluated(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                           ("x", "margin", "scale", "boundary", "members", "found_by")))

    def member(self) -> np.ndarray:
        return np.all(np.isfinite(self.members) & (self.members >= 0), axis=1)

    def violating(self, tol: float) -> np.ndarray:
        """(S, K): member states where the target's margin is negative beyond rounding, or not finite."""
        bad = ~np.isfinite(self.margin) | (self.margin < -tol * (1.0 + np.abs(self.scale)))
        return bad & self.member()[:, None]

    def in_band(self, band: float) -> np.ndarray:
        """(S, K): member states on target k's boundary band ``0 ≤ value ≤ band``."""
        b = self.boundary
        return self.member()[:, None] & np.isfinite(b) & (b >= 0) & (b <= band)


class Search:
    """The compiled pieces of the search for one set of targets over one box: two programs of one batch size
    (``evaluate`` and ``iterate``: projection is descent with a zero step), whatever the stage."""

    def __init__(self, targets, low, high, band: float, batch: int):
        self.t = targets
        self.low = np.asarray(low, np.float64)
        self.width = np.asarray(high, np.float64) - self.low
        self.band = float(band)
        self.K = len(targets.names)
        self.batch = int(batch)
        low_j, width_j = jnp.asarray(self.low), jnp.asarray(self.width)
        n = self.low.shape[0]

        def to_x(s):
            return low_j + s * width_j

        def evaluate(s):
            x = to_x(s)
            margin, scale = targets.margins(x)
            return x, margin, scale, targets.boundary(x), targets.members(x)

        def residual(s, k):
            x = to_x(s)
            b = targets.boundary(x)[k]
            own = jnp.where(jnp.isfinite(b), b - jnp.clip(b, 0.0, self.band), 0.0)
            return jnp.concatenate([own[None], jnp.minimum(targets.members(x), 0.0)])

        n_res = len(targets.member_names) + 1
        jac = jax.jacfwd if n <= n_res else jax.jacrev  # forward mode where the state is the smaller side

        def project_step(s, k):
            r = residual(s, k)
            J = jac(residual)(s, k)
            ok = jnp.all(jnp.isfinite(r)) & jnp.all(jnp.isfinite(J))
            r, J = jnp.where(ok, r, 0.0), jnp.where(ok, J, 0.0)
            JJ = J @ J.T
            eps = 1e-12 * (1.0 + jnp.trace(JJ))
            delta = -J.T @ jnp.linalg.solve(JJ + eps * jnp.eye(JJ.shape[0]), r)
            norm = jnp.sqrt(jnp.sum(delta * delta))
            delta = jnp.where(norm > MAX_STEP, delta * (MAX_STEP / jnp.maximum(norm, 1e-300)), delta)
            delta = jnp.where(jnp.all(jnp.isfinite(delta)), delta, 0.0)
            return jnp.clip(s + delta, 0.0, 1.0)

        def margin_k(s, k):
            m, sc = targets.margins(to_x(s))
            return m[k] / (1.0 + jnp.abs(sc[k]))

        grad = (lambda f: lambda s, k: jax.jacfwd(f)(s, k)) if n <= 8 else jax.grad

        def member_margin(s, k):
            mem = targets.members(to_x(s))
            m = margin_k(s, k)
            return jnp.all(jnp.isfinite(mem) & (mem >= 0)), m

        def iterate(s, k, iters, lr):
            """``iters`` rounds of a projection step, then (``lr > 0``) a normalised descent step on the margin
            with its own step length per start: a step is kept only if it lands (after two projection steps)
            on a member state of smaller margin, and the length grows by 1.5 when kept, halves when not
            (so thin parts of the member set, e.g. 10 m from the chief in a 2 km box, are followed too).
            Returns the last state and the member state of least margin met (the last one where none was)."""

            def body(i, carry):
                s, step, best_s, best_m = carry
                s = project_step(s, k)
                is_member, m = member_margin(s, k)
                better = is_member & ((m < best_m) | ~jnp.isfinite(m))
                best_s, best_m = jnp.where(better, s, best_s), jnp.where(better, m, best_m)

                def descend(_):
                    g = grad(margin_k)(s, k)
                    g = jnp.where(jnp.isfinite(g), g, 0.0)
                    gn = jnp.sqrt(jnp.sum(g * g))
                    trial = jnp.clip(s - step * g / jnp.maximum(gn, 1e-300), 0.0, 1.0)
                    trial = project_step(project_step(trial, k), k)
                    t_member, t_m = member_margin(trial, k)
                    keep = t_member & (t_m < jnp.where(is_member, m, jnp.inf))
                    improves = keep & (t_m < best_m)
                    return (jnp.where(keep | ~is_member, trial, s), jnp.where(keep, 1.5 * step, 0.5 * step),
                            jnp.where(improves, trial, best_s), jnp.where(improves, t_m, best_m))

                # projection only (lr = 0, not batched): the descent half is not run at all
                return jax.lax.cond(lr > 0, descend, lambda _: (s, step, best_s, best_m), None)

            carry = (s, jnp.float64(lr), s, jnp.float64(jnp.inf))
            last, _, best_s, best_m = jax.lax.fori_loop(0, iters, body, carry)
            return last, jnp.where(jnp.isfinite(best_m) | jnp.isnan(best_m), best_s, last)

        self._evaluate = jax.jit(jax.vmap(evaluate))
        self._iterate = jax.jit(jax.vmap(iterate, in_axes=(0, 0, None, None)))

    def _blocks(self, s, fn):
        """``fn`` over ``s`` in blocks of the one compiled batch size (the last one padded)."""
        outs = []
        for i in range(0, len(s), self.batch):
            block = s[i : i + self.batch]
            out = fn(fixed_size(block, self.batch))
            outs.append([np.asarray(o)[: len(block)] for o in out])
        return [np.concatenate([o[j] for o in outs]) for j in range(len(outs[0]))]

    def evaluate(self, s: np.ndarray, found_by: str) -> Evaluated:
        """Evaluate states given in scaled coordinates."""
        out = self._blocks(s, lambda b: self._evaluate(jnp.asarray(b)))
        return Evaluated(*out, np.full(len(s), found_by, dtype=object))

    def iterate(self, s: np.ndarray, k: np.ndarray, iters: int, lr: float):
        """``(last, best)`` states of :func:`iterate` for the start states ``s`` and their targets ``k``."""
        sk = np.concatenate([s, np.asarray(k, np.float64)[:, None]], axis=1)
        return self._blocks(sk, lambda b: self._iterate(jnp.asarray(b[:, :-1]), jnp.asarray(b[:, -1], jnp.int32),
                                                        jnp.int32(iters), jnp.float64(lr)))

    def scaled(self, x: np.ndarray) -> np.ndarray:
        return (np.asarray(x) - self.low) / np.where(self.width > 0, self.width, 1.0)


def fixed_size(s: np.ndarray, size: int) -> np.ndarray:
    """``s`` padded (repeating its last row) or cut to ``size`` rows: one compiled batch size per stage."""
    if len(s) >= size:
        return s[:size]
    return np.concatenate([s, np.repeat(s[-1:], size - len(s), axis=0)])


def run_search(targets, low, high, *, samples: int, band: float, seed: int, boundary_starts: int,
               ascent_starts: int, ascent_steps: int, lr: float, batch: int) -> Evaluated:
    """Every state the three stages visited, evaluated (see the module docstring)."""
    search = Search(targets, low, high, band, batch)
    rng = np.random.default_rng(seed)
    n = len(np.asarray(low))
    s = rng.uniform(size=(samples, n))
    dense = search.evaluate(s, "sampling")
    found = [dense]
    ks = [k for k in range(search.K) if np.any(np.isfinite(dense.boundary[:, k]))]  # targets with a boundary
    nb = min(boundary_starts, samples)
    if ks and nb:
        start = np.concatenate([s[rng.permutation(samples)[:nb]] for _ in ks])
        kk = np.repeat(ks, nb)
        last, _ = search.iterate(start, kk, PROJECTION_ITERS, 0.0)
        found.append(search.evaluate(last, "projection"))
    so_far = Evaluated.concat(found)
    if ascent_starts > 0 and ascent_steps > 0:
        member = so_far.member()
        starts, kk = [], []
        for k in range(search.K):
            # the least margins among member states (relative), else the states closest to membership
            rel = so_far.margin[:, k] / (1.0 + np.abs(so_far.scale[:, k]))
            mem = np.where(np.isfinite(so_far.members), so_far.members, -1e30)
            shortfall = -np.sum(np.minimum(mem, 0.0), axis=1)  # how far outside the member set
            key = np.where(member, np.where(np.isfinite(rel), rel, -np.inf), 1e30 + shortfall)
            pick = np.argsort(key, kind="stable")[:ascent_starts]
            starts.append(search.scaled(so_far.x[pick]))
            kk.append(np.full(len(pick), k))
        _, best = search.iterate(np.concatenate(starts), np.concatenate(kk), ascent_steps, lr)
        found.append(search.evaluate(best, "descent"))
    return Evaluated.concat(found)
