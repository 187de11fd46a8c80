"""bevenv.agents: what plugs into bevenv's interfaces (predictors, perception, planners)."""

from . import predictors  # noqa: F401  (registers the built-in predictors)
