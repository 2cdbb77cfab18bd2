"""Stage 0: identification on the rig or its twin (paper Sec. 2 and 4).

* :func:`identify_ku` — closed-loop steady states on a grid from both ends of
  the stroke, least-squares ``u_ss(x1)``, ``k_u(x1)`` and ``mean(k_u^-1)``
  (:mod:`.ku`, settling criterion in :mod:`.steady`);
* :func:`identify_eigen` — open-loop symmetric doublet, damped-oscillation fit
  of the low-damped pole (:mod:`.eigen`);
* :func:`identify_gain` — closed-loop step, least-squares ``k_m`` against the
  model-side twin (:mod:`.gain`);
* :func:`validate_run` — re-simulate an archived run on the model, NRMSE of
  ``y`` and ``u`` (:mod:`.validate`).

Every experiment goes through the run engine, so it is archived (protocols
``identify-ku``, ``identify-eigen``, ``identify-gain``) and works with any
driver.  ``ku`` and ``gain`` write ``[actuator]`` keys to an
identified-parameters TOML that ``--config`` feeds back into design and run.
"""

from .common import (
    IdentificationError,
    Record,
    model_twin,
    nrmse_pct,
    simulate,
    write_identified,
)
from .eigen import (
    EigenResult,
    OscillationFit,
    eigen_plan,
    fit_free_oscillation,
    identify_eigen,
)
from .gain import (
    GainFit,
    GainResult,
    equivalent_k_m,
    fit_km,
    gain_plan,
    identify_gain,
    low_frequency_gain,
)
from .ku import (
    KuResult,
    UssFit,
    fit_uss,
    grid_points,
    identify_ku,
    ku_plans,
    parse_grid,
    settle_criterion,
)
from .steady import SettleCriterion, SteadyState, find_steady_state
from .validate import ValidationResult, plan_from_run, validate_run

__all__ = [
    "EigenResult",
    "GainFit",
    "GainResult",
    "IdentificationError",
    "KuResult",
    "OscillationFit",
    "Record",
    "SettleCriterion",
    "SteadyState",
    "UssFit",
    "ValidationResult",
    "eigen_plan",
    "equivalent_k_m",
    "find_steady_state",
    "fit_free_oscillation",
    "fit_km",
    "fit_uss",
    "gain_plan",
    "grid_points",
    "identify_eigen",
    "identify_gain",
    "identify_ku",
    "ku_plans",
    "low_frequency_gain",
    "model_twin",
    "nrmse_pct",
    "parse_grid",
    "plan_from_run",
    "settle_criterion",
    "simulate",
    "validate_run",
    "write_identified",
]
