"""Weather and daylight as numbers: what each of `scene.WEATHERS` x `scene.DAYLIGHTS` does to
the camera (light, colour, fog, rain, noise) and to the LiDAR (dropout, noise, range, clutter).
docs/sensors.md tabulates them.
"""

from __future__ import annotations

from dataclasses import dataclass

from ablate.sim.scene import DAYLIGHTS, WEATHERS, Scene


@dataclass(frozen=True)
class Daylight:
    ambient: float          # overall light level (1 = noon)
    tint: tuple             # RGB multiplier of the light
    sky_top: tuple          # sky colour at the zenith (RGB 0..1, before weather)
    sky_horizon: tuple      # sky colour at the horizon
    sun_elev_deg: float     # sun elevation (directional shading)
    sun_az_deg: float       # sun azimuth in the world frame (highway-env heading convention)
    lights_on: bool         # vehicles (ego included) drive with headlights / tail lights on


@dataclass(frozen=True)
class Weather:
    light: float            # multiplier on the daylight's ambient (clouds)
    saturation: float       # colour saturation of the scene
    overcast: float         # 0 = blue sky, 1 = uniform grey sky
    fog_m: float            # e-folding distance of the fog / haze, metres
    wet: float              # 0..1: darker road surface
    rain: float             # 0..1: streak density on the camera
    cam_noise: float        # pixel noise sigma at noon (0..1 units); grows in the dark
    lidar_drop: float       # fraction of LiDAR returns lost
    lidar_sigma: float      # LiDAR range noise sigma, metres
    lidar_range: float      # multiplier on the clear-weather LiDAR range
    lidar_clutter: float    # fraction of rays returning a spurious near hit (raindrops)
    directional: float      # weight of directional (sun) shading


DAYLIGHT_PARAMS = {
    "noon": Daylight(1.00, (1.00, 1.00, 1.00), (0.30, 0.50, 0.85), (0.72, 0.82, 0.93), 65, 30, False),
    "morning": Daylight(0.85, (1.00, 0.96, 0.88), (0.35, 0.52, 0.82), (0.85, 0.84, 0.82), 25, 100, False),
    "sunset": Daylight(0.70, (1.10, 0.82, 0.60), (0.30, 0.32, 0.60), (0.98, 0.62, 0.35), 6, 260, False),
    "dusk": Daylight(0.32, (0.80, 0.80, 1.05), (0.10, 0.12, 0.30), (0.45, 0.35, 0.45), -3, 280, True),
    "dawn": Daylight(0.42, (1.00, 0.85, 0.85), (0.22, 0.26, 0.50), (0.85, 0.62, 0.58), 2, 80, True),
    "night": Daylight(0.06, (0.70, 0.80, 1.10), (0.01, 0.015, 0.04), (0.05, 0.06, 0.10), -30, 0, True),
}

WEATHER_PARAMS = {
    #                 light  sat  overc  fog_m   wet  rain noise drop  sigma range clutter dirw
    "clear": Weather(1.00, 1.00, 0.00, 900.0, 0.0, 0.0, 0.008, 0.00, 0.02, 1.00, 0.000, 1.0),
    "cloudy": Weather(0.80, 0.75, 0.75, 450.0, 0.0, 0.0, 0.010, 0.00, 0.02, 1.00, 0.000, 0.3),
    "wet": Weather(0.85, 0.85, 0.45, 350.0, 0.8, 0.0, 0.010, 0.04, 0.03, 0.95, 0.000, 0.5),
    "mid_rain": Weather(0.65, 0.65, 0.90, 140.0, 0.9, 0.5, 0.012, 0.15, 0.05, 0.85, 0.002, 0.2),
    "hard_rain": Weather(0.50, 0.50, 1.00, 65.0, 1.0, 1.0, 0.016, 0.30, 0.08, 0.70, 0.006, 0.1),
    "fog": Weather(0.75, 0.40, 1.00, 20.0, 0.2, 0.0, 0.012, 0.05, 0.04, 0.50, 0.000, 0.1),
}


assert tuple(WEATHER_PARAMS) == WEATHERS and tuple(DAYLIGHT_PARAMS) == DAYLIGHTS, "scene.py names changed"


def conditions_of(scene: Scene) -> tuple[Weather, Daylight]:
    """The scene's weather and daylight parameters; a ValueError names the known ones."""
    try:
        return WEATHER_PARAMS[scene.weather], DAYLIGHT_PARAMS[scene.daylight]
    except KeyError:
        raise ValueError(f"unknown weather/daylight {scene.weather!r}/{scene.daylight!r} "
                         f"(known: {', '.join(WEATHERS)} / {', '.join(DAYLIGHTS)})") from None
