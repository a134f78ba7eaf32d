"""NLP / QP solvers of the optimised controllers, chosen by name (issue 15, item 1).

The refinement NLP (:mod:`lfgc_opt.refine.refiner`) and the gap-choosing optimised MPC
(:mod:`lfgc_opt.refine.optimised`) are CasADi ``nlpsol`` problems built once per controller.
A solver is named by a short string:

==================  =============================================================
name                solver
==================  =============================================================
``ipopt``           IPOPT (MUMPS, exact Hessian); the default of the refinement
``sqp``             ``sqpmethod`` + ``qrqp`` (Gauss-Newton Hessian, convex QPs)
``sqp-qrqp``        the same
``sqp-daqp``        ``sqpmethod`` + DAQP (dense active set)
``sqp-osqp``        ``sqpmethod`` + OSQP (ADMM, tight tolerances and polishing)
``fatrop``          FATROP (OCP interior point) on the stage-wise layout
``sqp-hpipm``       ``sqpmethod`` + HPIPM (OCP QP) on the stage-wise layout
==================  =============================================================

``sqpmethod`` and ``sqpmethod:<qp>`` are accepted as aliases. What CasADi 3.8.2's wheel
ships and what works on this NLP (measured on the US-101 replay steps, see
docs/refinement.md): qrqp is the fastest QP solver; DAQP works but is dense; OSQP needs
tolerances of 1e-8 to pass the 1e-5 feasibility check of the refinement and then takes
0.1-2.6 s. FATROP and HPIPM exploit an optimal-control structure (stage-wise variables
x0, u0, x1, ...; rows coupling only consecutive stages through the dynamics) that the
refinement NLP's own layout (all states, then all controls; rate rows coupling
consecutive controls) does not have -- CasADi rejects it at construction -- so for them
the NLP is rebuilt in the stage-wise layout of :mod:`lfgc_opt.refine.ocp` (same optimum).
qpOASES prints its licence banner on every construction and is not offered.

``jit`` options (:func:`jit_options`) compile the solver's functions with gcc
(``compiler = "shell"``); off by default: building takes 5-9 s per solver and saved
only ~10 % of the solve time on this NLP.
"""

from __future__ import annotations

from ..validation import LFGCInputError

#: Solver names -> (nlpsol plugin, QP solver of sqpmethod or None).
SOLVER_NAMES = {
    "ipopt": ("ipopt", None),
    "sqp": ("sqpmethod", "qrqp"),
    "sqp-qrqp": ("sqpmethod", "qrqp"),
    "sqp-daqp": ("sqpmethod", "daqp"),
    "sqp-osqp": ("sqpmethod", "osqp"),
    "fatrop": ("fatrop", None),
    "sqp-hpipm": ("sqpmethod", "hpipm"),
}
QP_SOLVERS = ("qrqp", "daqp", "osqp", "hpipm")


def solver_spec(name: str) -> tuple[str, str | None]:
    """``(nlpsol plugin, qpsol)`` of a solver name (see the module docstring); unknown
    names raise :class:`LFGCInputError` listing the known ones."""
    key = str(name).strip().lower()
    if key == "sqpmethod":
        key = "sqp"
    if key.startswith("sqpmethod:"):
        key = "sqp-" + key.split(":", 1)[1]
    if key not in SOLVER_NAMES:
        raise LFGCInputError(
            f"unknown solver {name!r}; expected one of {', '.join(SOLVER_NAMES)} "
            f"(or sqpmethod:<{'|'.join(QP_SOLVERS)}>)"
        )
    return SOLVER_NAMES[key]


def qpsol_options(qpsol: str, max_iter: int = 50) -> dict:
    """Quiet, non-throwing options of a QP solver inside ``sqpmethod``.

    ``max_iter`` bounds an active-set solver's iterations (the time of an infeasible QP).
    OSQP gets tolerances of 1e-8 and solution polishing: at its default 1e-3 the returned
    point violates the NLP's constraints by more than the refinement's ``feas_tol``."""
    if qpsol == "qrqp":
        return {"print_iter": False, "print_header": False, "print_info": False,
                "error_on_fail": False, "max_iter": max_iter}
    if qpsol == "daqp":
        return {"error_on_fail": False}
    if qpsol == "hpipm":
        return {"error_on_fail": False, "hpipm": {"iter_max": 2 * max_iter}}
    if qpsol == "osqp":
        return {"error_on_fail": False, "warm_start_primal": True,
                "osqp": {"verbose": False, "eps_abs": 1e-8, "eps_rel": 1e-8,
                         "polishing": True, "max_iter": 20000}}
    raise LFGCInputError(f"unknown QP solver {qpsol!r}; expected one of {', '.join(QP_SOLVERS)}")


def jit_options(flags: str = "-O2") -> dict:
    """CasADi options that compile the NLP's functions with gcc at construction."""
    return {"jit": True, "compiler": "shell", "jit_options": {"flags": [flags],
                                                              "verbose": False}}
