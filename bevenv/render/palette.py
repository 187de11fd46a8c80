"""Colours (RGB) shared by the camera renderer and the top-down panel."""

SKY_ZENITH = (110, 160, 215)
SKY_HORIZON = (200, 220, 235)
GRASS = (96, 118, 76)
ASPHALT = (72, 72, 78)
PAINT = (235, 235, 230)
EGO = (230, 80, 60)
# Body colours: none within 40 (on its most different channel) of asphalt or grass.
VEHICLES = (
    (200, 60, 60), (60, 110, 200), (220, 200, 70), (230, 230, 230), (18, 20, 26),
    (120, 170, 90), (190, 120, 60), (150, 90, 170), (90, 180, 190), (170, 170, 175),
)
MAP_CLASSES = {  # by MapClass value, for the top-down panel
    0: (255, 160, 40),   # divider
    1: (230, 40, 40),    # boundary
    2: (40, 200, 90),    # ped crossing
    3: (120, 120, 130),  # centerline
}


def vehicle_color(track_id: int) -> tuple[int, int, int]:
    return VEHICLES[int(track_id) % len(VEHICLES)]
