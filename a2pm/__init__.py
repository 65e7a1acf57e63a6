"""a2pm: area-to-point matching (MESA / DMESA) on top of Segment-Anything areas."""

from .errors import A2PMError, ConfigError, DataError, InputError, ModelError

__version__ = "0.1.0"

__all__ = ["A2PMError", "ConfigError", "DataError", "InputError", "ModelError", "__version__"]
