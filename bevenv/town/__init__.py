"""Town-v0: generated road networks with traffic, for maps no model has seen.

- :func:`generate_network` builds the map of a map seed (``network.py``), checked by
  :func:`check_map` (``validity.py``) before it is returned;
- :class:`TownSimEnv` runs highway-env traffic on it (``sim.py``, ``traffic.py``);
- :func:`split_of` / :func:`map_seeds` give the fixed train / val / test partition of
  map seeds (``splits.py``);
- :func:`draw_gallery` draws maps as a contact sheet (``gallery.py``).
"""

from .network import Junction, TownConfig, TownMap, generate_network
from .splits import SPLITS, map_seeds, split_of
from .validity import InvalidMapError, check_map

__all__ = [
    "InvalidMapError", "Junction", "SPLITS", "TownConfig", "TownMap", "check_map", "draw_gallery",
    "generate_network", "map_seeds", "split_of", "TownSimEnv",
]


def __getattr__(name: str):
    # The simulator and the gallery pull in highway-env's envs and the renderer: load on use.
    if name == "TownSimEnv":
        from .sim import TownSimEnv
        return TownSimEnv
    if name == "draw_gallery":
        from .gallery import draw_gallery
        return draw_gallery
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
