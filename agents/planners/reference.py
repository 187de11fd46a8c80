"""The privileged reference driver: highway-env's IDM/MOBIL takes the ego's place.

:class:`ReferencePlanner` plans nothing itself: the runner builds its env with
``ego="autopilot"``, so highway-env's ``IDMVehicle`` (IDM car following, MOBIL lane changes)
drives the ego along its route with full knowledge of the other vehicles' states. Its
rollout of each scenario and seed gives the progress the closed-loop ``progress`` metric is
normalised by (nuPlan normalises by the logged expert).
"""

from __future__ import annotations

from ...types import Forecast
from ...planner import Planner, register_planner


@register_planner("reference")
class ReferencePlanner(Planner):
    name = "reference"
    autopilot = True
    uses_forecasts = False

    def act(self, observation: dict, forecast: Forecast | None):
        """Ignored by an ``ego="autopilot"`` env; returns the idle action for the action space."""
        return self.spec.idle() if self.spec is not None else 1
