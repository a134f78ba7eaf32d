"""Stage-wise (optimal-control) layout of the refinement NLP for FATROP and HPIPM.

The refinement NLP of :mod:`lfgc_opt.refine.refiner` stores all knot states, then all knot
controls; its rate rows, first-order-hold substeps and lateral-jerk residuals couple the
controls of consecutive knots. FATROP (an OCP interior-point solver) and HPIPM (an OCP
QP solver, inside ``sqpmethod``) need the stage structure: variables
``x_0, u_0, x_1, u_1, ..., x_{K-1}`` and every row depending on one stage only, except
the gap-closing rows ``x_{k+1} = F(x_k, u_k)``.

:class:`StageSolver` rebuilds the same NLP in that layout: stage state
``X_k = [x, y, v, psi, a, delta_f]`` (the knot state and control), stage control
``W_k = U_{k+1} - U_k`` (the knot increment). Every residual and constraint row of the
original NLP depends on at most two consecutive knots k, k+1 (checked); it is written on
stage k by substituting ``U_{k+1} = U_k + W_k`` and ``S_{k+1} = F_k(X_k, W_k)`` (the
Euler rollout over the knot interval, equal to ``S_{k+1}`` wherever the gap-closing
rows hold). The original multiple-shooting defects become the gap-closing rows
``X_{k+1} - [F_k(X_k, W_k); U_k + W_k] = 0``. Same optimum, same bounds; the adapter
maps the initial guess, bounds and solution between the two layouts, so
:class:`~lfgc_opt.refine.refiner.TrajectoryRefiner` uses it like any ``nlpsol`` (primal warm
starts only).
"""

from __future__ import annotations

import numpy as np

from ..dynamics import euler_step
from ..validation import LFGCInputError


class StageSolver:
    """An ``nlpsol``-like callable over the stage layout of ``refiner``'s NLP.

    ``plugin``: ``"fatrop"`` (exact Hessian, structure detection ``auto``) or
    ``"sqpmethod"`` with ``qpsol = "hpipm"`` (Gauss-Newton Hessian of the residuals).
    """

    def __init__(self, refiner, plugin: str, qpsol: str | None = None,
                 options: dict | None = None):
        import casadi as ca

        sym = refiner._sym
        z, p, r, g = sym["z"], sym["p"], sym["r"], sym["g"]
        K, sub, dt, rc = refiner.n_knots, refiner.sub, refiner.dt, refiner.rc
        nS = 4 * K
        self.K, self.nS, self.nz, self.ng = K, nS, refiner.nz, refiner.ng
        knot = np.concatenate([np.arange(nS) // 4, (np.arange(nS, refiner.nz) - nS) // 2])
        X = [ca.SX.sym(f"X{k}", 6) for k in range(K)]
        W = [ca.SX.sym(f"W{k}", 2) for k in range(K - 1)]

        def zmap(k):
            """Indices in z of knot k's state and control."""
            return list(range(4 * k, 4 * k + 4)) + [nS + 2 * k, nS + 2 * k + 1]

        ends = []
        for k in range(K - 1):
            s, u0, u1 = X[k][:4], X[k][4:], X[k][4:] + W[k]
            for j in range(sub):
                s = euler_step(s, u0 + (u1 - u0) * (j / sub), dt, refiner.params)
            ends.append(ca.vertcat(s, u1))
        frm, to = [], []
        for k in range(K):
            idx = zmap(k)
            src = ca.vertcat(*[z[i] for i in idx])
            if k < K - 1:
                nxt = ca.vertcat(*[z[i] for i in zmap(k + 1)])
                frm.append(ca.vertcat(src, nxt))
                to.append(ca.vertcat(X[k], ends[k]))
            else:
                frm.append(src)
                to.append(X[k])

        def stage_rows(expr, skip=0):
            """Rows of ``expr`` grouped by stage (the lowest knot they depend on), each
            group substituted into that stage's variables; the original row indices."""
            sp = ca.jacobian(expr, z).sparsity()
            rowptr, cols = sp.get_crs()
            groups = {k: [] for k in range(K)}
            for i in range(skip, expr.numel()):
                ks = {int(knot[c]) for c in cols[rowptr[i]:rowptr[i + 1]]}
                lo = min(ks) if ks else 0
                if ks and max(ks) - lo > 1:
                    raise LFGCInputError(f"row {i} couples knots {sorted(ks)}: not stage-wise")
                groups[lo].append(i)
            out = {}
            for k, rows in groups.items():
                if rows:
                    e = ca.vertcat(*[expr[i] for i in rows])
                    out[k] = (ca.substitute(e, frm[k], to[k]), rows)
            return out

        res = stage_rows(r)
        rows_g = stage_rows(g, skip=refiner.n_dyn)  # the defects become gap-closing rows
        xs, gs, self._g_src, eq = [], [], [], []
        for k in range(K):
            xs.append(X[k])
            if k < K - 1:
                xs.append(W[k])
                gs.append(X[k + 1] - ends[k])
                self._g_src += [-1] * 6
                eq += [True] * 6
            if k in rows_g:
                e, src = rows_g[k]
                gs.append(e)
                self._g_src += src
                eq += [False] * len(src)
        x_new = ca.vertcat(*xs)
        r_new = ca.vertcat(*[res[k][0] for k in sorted(res)])
        lin = ca.substitute(sym["linear"], z, self._z_of(X, ca))
        f_new = ca.sumsqr(r_new) + lin
        g_new = ca.vertcat(*gs)
        self._g_src = np.array(self._g_src)
        self.nx = x_new.numel()
        nlp = {"x": x_new, "p": p, "f": f_new, "g": g_new}
        opts = {"print_time": False, "error_on_fail": False}
        if plugin == "fatrop":
            opts.update({"expand": True, "structure_detection": "auto", "equality": eq,
                         "fatrop.print_level": 0, "fatrop.max_iter": rc.max_iter_ipopt,
                         "fatrop.tol": 1e-6})
        elif plugin == "sqpmethod":
            lam_f = ca.SX.sym("lam_f")
            lam_g = ca.SX.sym("lam_g", g_new.numel())
            jr = ca.jacobian(r_new, x_new)
            hgn = lam_f * 2 * ca.mtimes(jr.T, jr) + 1e-8 * ca.SX.eye(self.nx)
            hess = ca.Function("nlp_hess_l", [x_new, p, lam_f, lam_g], [hgn],
                               ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])
            opts.update({"print_header": False, "print_iteration": False,
                         "print_status": False, "qpsol": qpsol or "hpipm",
                         "max_iter": rc.max_iter_sqp, "tol_pr": 1e-7, "tol_du": 1e-4,
                         "hess_lag": hess,
                         "qpsol_options": {"error_on_fail": False,
                                           "hpipm": {"iter_max": rc.max_iter_qp * 2}}})
        else:
            raise LFGCInputError(f"StageSolver: unknown plugin {plugin!r}")
        opts.update(options or {})
        self._solver = ca.nlpsol(f"refine_stage_{plugin}", plugin, nlp, opts)
        # Index maps between the layouts.
        pos, self._X_pos, self._W_pos = 0, [], []
        for k in range(K):
            self._X_pos.append(np.arange(pos, pos + 6))
            pos += 6
            if k < K - 1:
                self._W_pos.append(np.arange(pos, pos + 2))
                pos += 2
        self._zidx = np.array([zmap(k) for k in range(K)])  # (K, 6)

    @staticmethod
    def _z_of(X, ca):
        S = [X[k][:4] for k in range(len(X))]
        U = [X[k][4:] for k in range(len(X))]
        return ca.vertcat(*S, *U)

    # ---------------------------------------------------------------- mapping
    def to_stage(self, zv) -> np.ndarray:
        zv = np.asarray(zv, dtype=float).ravel()
        out = np.zeros(self.nx)
        for k in range(self.K):
            out[self._X_pos[k]] = zv[self._zidx[k]]
            if k < self.K - 1:
                out[self._W_pos[k]] = zv[self._zidx[k + 1, 4:]] - zv[self._zidx[k, 4:]]
        return out

    def from_stage(self, xv) -> np.ndarray:
        xv = np.asarray(xv, dtype=float).ravel()
        out = np.zeros(self.nz)
        for k in range(self.K):
            out[self._zidx[k]] = xv[self._X_pos[k]]
        return out

    def _bounds_x(self, lbx, ubx):
        lo, hi = np.full(self.nx, -np.inf), np.full(self.nx, np.inf)
        for k in range(self.K):
            lo[self._X_pos[k]] = np.asarray(lbx)[self._zidx[k]]
            hi[self._X_pos[k]] = np.asarray(ubx)[self._zidx[k]]
        return lo, hi

    def _bounds_g(self, lbg, ubg):
        src = self._g_src
        lo, hi = np.zeros(len(src)), np.zeros(len(src))
        m = src >= 0
        lo[m], hi[m] = np.asarray(lbg)[src[m]], np.asarray(ubg)[src[m]]
        return lo, hi

    # ------------------------------------------------------------- nlpsol API
    def __call__(self, x0, p, lbx, ubx, lbg, ubg, lam_x0=None, lam_g0=None):
        lx, ux = self._bounds_x(lbx, ubx)
        lg, ug = self._bounds_g(lbg, ubg)
        sol = self._solver(x0=self.to_stage(x0), p=p, lbx=lx, ubx=ux, lbg=lg, ubg=ug)
        return {"x": self.from_stage(np.asarray(sol["x"])), "f": sol["f"],
                "lam_x": np.zeros(self.nz), "lam_g": np.zeros(self.ng)}

    def stats(self) -> dict:
        return self._solver.stats()
