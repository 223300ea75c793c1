"""vsjax: volume-scattering parameters of translucent plates, by Monte Carlo in JAX."""

import jax as _jax

# vsjax computes in float64 unless asked for float32 (see README, Conventions)
_jax.config.update("jax_enable_x64", True)

from ._dataset import (
    DataError as DataError,
    ValidationReport as ValidationReport,
    host_index as host_index,
    make_dataset as make_dataset,
    read_dataset as read_dataset,
    validate as validate,
    write_csv as write_csv,
    write_netcdf as write_netcdf,
)
from ._estimate import Estimate as Estimate, forward as forward, forward_batch as forward_batch, integrals as integrals
from ._instrument import (
    Goniometer as Goniometer,
    IntegratingSphere as IntegratingSphere,
    goniometer_integrals as goniometer_integrals,
    sphere_values as sphere_values,
)
from ._interface import AbstractFace as AbstractFace, Rough as Rough, Smooth as Smooth, cos_snell as cos_snell, fresnel_r as fresnel_r
from ._phase import (
    AbstractPhase as AbstractPhase,
    GeneralizedHG as GeneralizedHG,
    HenyeyGreenstein as HenyeyGreenstein,
    Isotropic as Isotropic,
)
from ._peak import PeakFit as PeakFit, recover_relief as recover_relief, recover_relief_from_dataset as recover_relief_from_dataset
from ._relief import AbstractRelief as AbstractRelief, Beckmann as Beckmann, GGX as GGX, Tabulated as Tabulated
from ._slab import Medium as Medium, Slab as Slab
from ._version import __version__ as __version__
from ._walk import AngularGrid as AngularGrid, Walk as Walk, WalkTally as WalkTally, ballistic as ballistic, walk as walk
