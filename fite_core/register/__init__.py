"""Scans without fits: the body's pose, translation and shape fitted to scans of a clothed person.

Entry: :func:`fite_core.register.fit.register_scans` (``fite_core.jobs.register_job`` for the CLI and
the workers); settings :class:`~fite_core.register.config.RegisterConfig` (presets ``fast``, ``default``).
"""

from fite_core.register.config import REGISTER_PRESETS, LossWeights, OptimConfig, RegisterConfig, ScanPrepConfig
from fite_core.register.fit import register_scans
from fite_core.register.inputs import RegisterScan, load_register_scan, prepare_scan
from fite_core.register.result import RegistrationResult, ScanRegistration, ScanResidual, write_registration

__all__ = [
    "REGISTER_PRESETS",
    "LossWeights",
    "OptimConfig",
    "RegisterConfig",
    "RegisterScan",
    "RegistrationResult",
    "ScanPrepConfig",
    "ScanRegistration",
    "ScanResidual",
    "load_register_scan",
    "prepare_scan",
    "register_scans",
    "write_registration",
]
