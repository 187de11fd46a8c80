"""Map-BEV perception models: image backbone, LSS / BEVFormer-style PV2BEV, streaming
temporal fusion, MapTR-style decoder with Laplace uncertainty; training, evaluation,
benchmark and the in-loop :class:`~bevenv.agents.perception.runtime.MapPerception`.

Heavy modules (torch) load on first use: ``from bevenv.agents.perception.runtime import
MapPerception``.
"""

from .config import CONFIG_NAMES, MapModelConfig, get_config

__all__ = ["CONFIG_NAMES", "MapModelConfig", "get_config"]
