"""The brachiator's learned-dynamics task (R12-R15): what is learned, by which learner, and
the true robots the plans meet.

- :data:`BRACHIATION`: the learned residual, q'' (rows 2, 3 of x') from
  z = [q, q', qm, qm', u], with the input normalisation of LWPR in the thesis (ch. 6);
- :func:`learner_config`: the learner of every run (10 inputs, 2 outputs);
- :func:`true_robot_mass` (Table 6.1's link 1, or a shifted link-1 mass) and
  :func:`true_robot_kappa` (another MACCEPA spring constant): the real robots;
- :func:`jitter_targets`: the pre-training variants' perturbation of the bar distances.
"""

from __future__ import annotations

from collections.abc import Callable

import jax.numpy as jnp
import numpy as np

from ..learning import ilqg_ld as ld
from ..learning import local_regression as lr
from ..models import brachiation as br

__all__ = ["BRACHIATION", "KAPPA_TRUE", "TABLE_6_1", "TARGET_JITTER_M", "jitter_targets", "learner_config",
           "true_robot_kappa", "true_robot_mass"]

#: The real robot's link 1 in Table 6.1 of the thesis (kg, kg m^2, m).
TABLE_6_1 = {"m1": 1.240, "I1": 0.0278, "lc1": 0.350}
#: R14's true MACCEPA spring constant (N/m; the model has 771).
KAPPA_TRUE = 650.0
#: Standard deviation (m) of the bar distances of the pre-training variants.
TARGET_JITTER_M = 0.02

#: The brachiator's learned residual: q'' (rows 2, 3 of x') from z = [q, q', qm, qm', u],
#: with the thesis' LWPR input normalisation (ch. 6); the plant is params["robot"].
BRACHIATION = ld.Residual(state_rows=(2, 3), state_inputs=tuple(range(8)), control_inputs=(0, 1),
                          norm_in=(1.0, 1.0, 5.0, 5.0, 1.0, 1.0, 10.0, 10.0, 1.0, 1.0), plant_keys=("robot",))


def learner_config(max_fields: int = 64, seed: int = 0, field_buckets: bool = True) -> lr.LocalRegressionConfig:
    """The learner of every run: 10 inputs, 2 outputs, thesis norm_in, otherwise the defaults."""
    return BRACHIATION.config(max_fields=max_fields, seed=seed, field_buckets=field_buckets)



def true_robot_mass(dm: float | None = None) -> br.BrachiationParams:
    """Table 6.1's link 1 (dm None), or link-1 mass shifted by dm kg (I1, lc1 nominal)."""
    p = br.BrachiationParams()
    m, inertia, lc = (np.array(a, dtype=float) for a in (p.links.m, p.links.I, p.links.lc))
    if dm is None:
        m[0], inertia[0], lc[0] = TABLE_6_1["m1"], TABLE_6_1["I1"], TABLE_6_1["lc1"]
    else:
        m[0] += dm
    return p._replace(links=p.links._replace(m=m, I=inertia, lc=lc))


def true_robot_kappa(kappa: float = KAPPA_TRUE) -> br.BrachiationParams:
    """The robot with the MACCEPA spring constant kappa_s = kappa (N/m) (R14: 650 instead of 771)."""
    p = br.BrachiationParams()
    return p._replace(maccepa=p.maccepa._replace(kappa_s=kappa))


def jitter_targets(spread: float) -> Callable[[dict, np.random.Generator], dict]:
    """perturb for ilqg_ld: every bar distance moved by N(0, spread^2) m."""
    def perturb(params, rng):
        d = rng.normal(0.0, spread, params["target"].shape[0])
        return dict(params, target=params["target"].at[:, 0].add(jnp.asarray(d)))
    return perturb
