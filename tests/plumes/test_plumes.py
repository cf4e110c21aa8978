"""Every built-in plume: finite values and finite gradients at the hard points of its geometry."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from infomarl.plumes import GaussianPlume, IsotropicPlume, SourceParams

# The points where a plume's formula is singular or under/overflows, source at the origin.
GAUSSIAN_POINTS = {
    "at_source": (0.0, 0.0),
    "boundary_d0": (0.0, 3.0),
    "boundary_d0_centre_offset": (0.0, 1e-3),
    "upwind": (-20.0, 1.0),
    "inside_min_distance": (0.5, 0.2),
    "at_min_distance": (1.0, 0.0),
    "downwind": (80.0, 2.0),
    "far_downwind": (1e6, 0.0),
    "far_crosswind": (1e6, 1e5),
    "far_upwind": (-1e6, 0.0),
}
ISOTROPIC_POINTS = {
    "at_source": (0.0, 0.0),
    "inside_detector": (0.3, -0.2),
    "detector_edge": (1.0, 0.0),
    "near": (3.0, 1.0),
    "far_downwind": (1e6, 0.0),
    "far_upwind": (-1e6, 0.0),
    "far_crosswind": (0.0, 1e6),
}
# (plume, the field evaluated, whether it is a non-negative quantity, its points)
PLUMES = {
    "gaussian_rural_A": (GaussianPlume(stability="A", release_height=0.0, sensor_height=0.0),
                         lambda p, s, z: p.concentration(s, z), True, GAUSSIAN_POINTS),
    "gaussian_urban_F": (GaussianPlume(stability="F", urban=True, release_height=0.0,
                                       sensor_height=0.0),
                         lambda p, s, z: p.concentration(s, z), True, GAUSSIAN_POINTS),
    "isotropic_2d_rate": (IsotropicPlume(dim=2), lambda p, s, z: p.hit_rate(s, z), True,
                          ISOTROPIC_POINTS),
    "isotropic_3d_rate": (IsotropicPlume(dim=3), lambda p, s, z: p.hit_rate(s, z), True,
                          ISOTROPIC_POINTS),
    "isotropic_2d_log_rate": (IsotropicPlume(dim=2), lambda p, s, z: p.log_hit_rate(s, z),
                              False, ISOTROPIC_POINTS),
    "isotropic_3d_log_rate": (IsotropicPlume(dim=3), lambda p, s, z: p.log_hit_rate(s, z),
                              False, ISOTROPIC_POINTS),
}
CASES = [pytest.param(name, point, id=f"{name}-{pid}")
         for name, (_, _, _, points) in PLUMES.items() for pid, point in points.items()]


@eqx.filter_jit
def _value_and_grads(plume, f, params, xy):
    """``f`` and its gradients w.r.t. the plume's numeric fields, the source and ``xy``."""
    return (f(plume, params, xy), eqx.filter_grad(f)(plume, params, xy),
            jax.grad(f, argnums=1)(plume, params, xy), jax.grad(f, argnums=2)(plume, params, xy))


@pytest.mark.parametrize("name, xy", CASES)
def test_finite_values_and_gradients(name, xy):
    plume, f, non_negative, _ = PLUMES[name]
    src = SourceParams(jnp.array(0.0), jnp.array(0.0), jnp.array(0.0))
    value, *grads = _value_and_grads(plume, f, src, jnp.array(xy))
    assert np.isfinite(value)
    if non_negative:
        assert float(value) >= 0
    for leaf in jax.tree_util.tree_leaves(grads):  # plume fields, source, xy
        assert np.all(np.isfinite(leaf)), (name, xy, leaf)
