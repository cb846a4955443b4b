"""Sensors as the real robot has them: wrist RGB camera, two GelSight-style pads, a wrist F/T.

Each reads only what its physical counterpart could (rendered pixels, the gel's indentation, the
force at the flange) plus configured noise; none reads privileged state such as the socket pose.
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import mujoco
import numpy as np

from cdp_sim.config import CameraConfig, NoiseConfig, TactileConfig
from cdp_sim.scene import PLUG_GROUP

TACTILE_FINGERS = ("left", "right")  # the gripper fingers, each with a GelSight pad
MARKER_CONTRAST = 0.7  # a marker's centre transmits 30 % of the light


class WristCamera:
    """Offscreen RGB render of the ``wrist`` camera (EGL/OSMesa; shadows and reflections off)."""

    def __init__(self, model: mujoco.MjModel, cfg: CameraConfig, noise_std: float):
        self.cfg = cfg
        self.noise_std = noise_std
        self._renderer = mujoco.Renderer(model, height=cfg.height_px, width=cfg.width_px)
        flags = self._renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = False
        self._option = mujoco.MjvOption()
        self._option.sitegroup[:] = 0  # sites are bookkeeping, not scenery

    @property
    def shape(self) -> tuple[int, int, int]:
        if self.cfg.crop_px is None:
            return (self.cfg.height_px, self.cfg.width_px, 3)
        _, _, w, h = self.cfg.crop_px
        return (h, w, 3)

    def read(self, data: mujoco.MjData, rng: np.random.Generator) -> np.ndarray:
        self._renderer.update_scene(data, camera="wrist", scene_option=self._option)
        image = self._renderer.render()
        if self.cfg.crop_px is not None:
            x, y, w, h = self.cfg.crop_px
            image = image[y:y + h, x:x + w]
        return _add_noise(image, self.noise_std, rng)

    def close(self) -> None:
        self._renderer.close()


def _add_noise(image: np.ndarray, std: float, rng: np.random.Generator) -> np.ndarray:
    if std <= 0:
        return np.ascontiguousarray(image)
    noisy = image.astype(np.float32) + rng.normal(0.0, std, image.shape).astype(np.float32)
    return np.clip(noisy, 0, 255).astype(np.uint8)


class TactilePad:
    """A GelSight-style image of one gel pad.

    The gel's indentation is found by casting one ray per pixel (``mj_multiRay``, in C) from behind
    the pad through its surface onto the plug geoms; the indentation map is softened as an elastomer
    would be, turned into surface normals from its gradients and shaded by three coloured lights,
    over a fixed illumination background as a real sensor's reference frame shows.
    """

    _FAR_M = 0.25  # ray origin behind the pad: rays are then parallel to within 2°

    def __init__(self, model: mujoco.MjModel, site: str, cfg: TactileConfig, noise_std: float, pattern_seed: int):
        self.cfg = cfg
        self.noise_std = noise_std
        self.site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site)
        h, w = cfg.height_px, cfg.width_px
        half = cfg.pad_size_m / 2
        # Pixel centres on the gel surface, in the pad site frame (u along site x, v along site z; row 0 on top).
        u = (np.arange(w) + 0.5) / w * 2 * half - half
        v = half - (np.arange(h) + 0.5) / h * 2 * half
        uu, vv = np.meshgrid(u, v)
        self._surface_local = np.stack([uu, np.zeros_like(uu), vv], axis=-1).reshape(-1, 3)
        self._geomgroup = np.zeros(6, np.uint8)
        self._geomgroup[PLUG_GROUP] = 1
        self._geomid = np.zeros(h * w, np.int32)
        self._dist = np.zeros(h * w, np.float64)
        self.pixel_m = cfg.pad_size_m / w
        self._lights, self._colours = _gelsight_lights(cfg.light_elevation_deg)
        self.background = _gelsight_background(h, w, pattern_seed)
        # Marker rest places (row, column, in pixels) on the unloaded gel; unused when marker_pitch_m is 0.
        pitch_px = max(cfg.marker_pitch_m, self.pixel_m) / self.pixel_m
        rows, cols = np.meshgrid(np.arange(pitch_px / 2, h, pitch_px), np.arange(pitch_px / 2, w, pitch_px),
                                 indexing="ij")
        self._marker_rc = np.stack([rows.ravel(), cols.ravel()], axis=1)
        self._marker_px = np.clip(self._marker_rc.astype(int), 0, [h - 1, w - 1])

    def _contact(self, model: mujoco.MjModel, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """How far the plug presses into the gel at each pixel, in metres (0 where untouched), (h, w); and the
        hit mask (h*w,) with the world points the rays hit (n_hit, 3)."""
        origin_site = data.site_xpos[self.site_id]
        rot = data.site_xmat[self.site_id].reshape(3, 3)
        into_gel = rot[:, 1]
        points = origin_site + self._surface_local @ rot.T
        origin = origin_site + self._FAR_M * into_gel
        rays = points - origin
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        mujoco.mj_multiRay(model, data, origin, rays.ravel(), self._geomgroup, 0, -1, self._geomid, self._dist,
                           None, len(self._dist), 2 * self._FAR_M)
        hit = self._dist >= 0
        depth = np.zeros(len(self._dist))
        hits = origin + rays[hit] * self._dist[hit, None]
        depth[hit] = (hits - origin_site) @ into_gel
        depth = np.clip(depth, 0.0, self.cfg.gel_thickness_m)
        return depth.reshape(self.cfg.height_px, self.cfg.width_px).astype(np.float32), hit, hits

    def _shear_field_m(self, data: mujoco.MjData, hit: np.ndarray, hits: np.ndarray,
                       gel_displacement: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
        """The gel surface's displacement along the pad (u, v), (h, w, 2) in metres: where the housing touches
        it sticks to it and moves with it (less any slip of the housing over the gel); around the contact it relaxes
        over ~1 mm."""
        h, w = self.cfg.height_px, self.cfg.width_px
        rot = data.site_xmat[self.site_id].reshape(3, 3)
        field = np.zeros((h * w, 2))
        if hit.any():
            field[hit] = gel_displacement(hits) @ rot[:, [0, 2]]
        field = field.reshape(h, w, 2).astype(np.float32)
        return cv2.GaussianBlur(field, (0, 0), sigmaX=max(1e-3 / self.pixel_m, 0.5))

    def _markers(self, shear_m: np.ndarray) -> np.ndarray:
        """Marker darkness in [0, 1] per pixel: dots on a grid, each displaced by the shear at its rest place."""
        h, w = self.cfg.height_px, self.cfg.width_px
        at = shear_m[self._marker_px[:, 0], self._marker_px[:, 1]]
        cc = self._marker_rc[:, 1] + at[:, 0] / self.pixel_m  # u runs along the columns
        rr = self._marker_rc[:, 0] - at[:, 1] / self.pixel_m  # v runs up, rows down
        sigma_px = self.cfg.marker_radius_m / self.pixel_m
        y, x = np.arange(h) + 0.5, np.arange(w) + 0.5
        gy = np.exp(-((y[None, :] - rr[:, None]) ** 2) / (2 * sigma_px ** 2))  # (markers, h)
        gx = np.exp(-((x[None, :] - cc[:, None]) ** 2) / (2 * sigma_px ** 2))  # (markers, w)
        return np.clip(gy.T @ gx, 0.0, 1.0)

    def shade(self, indentation_m: np.ndarray, rng: np.random.Generator,
              shear_m: np.ndarray | None = None) -> np.ndarray:
        """The RGB tactile image for an indentation map (and, with markers, the gel's shear field)."""
        # Elastomer spreads a sharp edge over ~0.3 mm.
        soft = cv2.GaussianBlur(indentation_m, (0, 0), sigmaX=max(0.3e-3 / self.pixel_m, 0.5))
        gy, gx = np.gradient(soft, self.pixel_m)
        normals = np.stack([-gx, gy, np.ones_like(gx)], axis=-1)
        normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
        flat = self._lights[:, 2]
        shading = normals @ self._lights.T - flat  # (h, w, 3 lights), 0 on a flat gel
        image = self.background + 180.0 * shading @ self._colours
        # Pressed gel shows the housing's surface through the membrane: slightly darker.
        image -= 40.0 * (soft / self.cfg.gel_thickness_m)[..., None]
        if self.cfg.marker_pitch_m > 0:
            shear_m = np.zeros((*soft.shape, 2)) if shear_m is None else shear_m
            image *= 1.0 - MARKER_CONTRAST * self._markers(shear_m)[..., None]
        return _add_noise(np.clip(image, 0, 255), self.noise_std, rng)

    def read(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator,
             gel_displacement: Callable[[np.ndarray], np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """(RGB image, indentation); ``gel_displacement`` maps world points on the plug to how far the gel
        touching them moved since the grasp, which moves the markers."""
        depth, hit, hits = self._contact(model, data)
        shear = self._shear_field_m(data, hit, hits, gel_displacement) if self.cfg.marker_pitch_m > 0 else None
        return self.shade(depth, rng, shear), depth


def _gelsight_lights(elevation_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Three lights 120° apart around the pad, red, green and blue as in a GelSight sensor."""
    el = np.deg2rad(elevation_deg)
    az = np.deg2rad([90.0, 210.0, 330.0])
    lights = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.full(3, np.sin(el))], axis=1)
    colours = np.array([[1.0, 0.15, 0.1], [0.1, 1.0, 0.15], [0.15, 0.1, 1.0]])
    return lights, colours


def _gelsight_background(h: int, w: int, seed: int) -> np.ndarray:
    """The unloaded gel: an uneven LED illumination that differs from sensor to sensor."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    base = np.array([118.0, 128.0, 122.0])
    gradient = np.stack([xx, yy, 1 - xx], axis=-1) * rng.uniform(10, 25, 3)
    vignette = -30.0 * ((xx - 0.5) ** 2 + (yy - 0.5) ** 2)[..., None]
    return (base + gradient + vignette).astype(np.float32)


class ForceTorqueSensor:
    """6-axis wrist F/T between flange and gripper, in a frame aligned with the world.

    Convention: +Fz when the environment pushes the plug up (pressing down on the socket reads
    positive). Like a real sensor's DSP, it low-passes the wrench (first order, ``cutoff_hz``), which
    also keeps single-physics-step contact impulses out of the readings. Readings carry a per-episode
    bias and white noise; ``tare`` removes the mean reading taken while the hand is at rest at
    episode start, so the gripper's weight and the bias vanish.
    """

    def __init__(self, model: mujoco.MjModel, noise: NoiseConfig, cutoff_hz: float):
        self.noise = noise
        self.cutoff_hz = cutoff_hz
        self._filtered = np.zeros(6)
        force_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, "ft_force")
        torque_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, "ft_torque")
        self._force_adr = model.sensor_adr[force_id]
        self._torque_adr = model.sensor_adr[torque_id]
        self.bias = np.zeros(6)
        self.offset = np.zeros(6)
        self._std = np.array([noise.force_std_n] * 3 + [noise.torque_std_nm] * 3)

    def reset(self, rng: np.random.Generator, data: mujoco.MjData) -> None:
        n = self.noise
        self.bias = rng.uniform(-1, 1, 6) * np.array([n.force_bias_n] * 3 + [n.torque_bias_nm] * 3)
        self.offset = np.zeros(6)
        self._filtered = self.instantaneous(data)

    def instantaneous(self, data: mujoco.MjData) -> np.ndarray:
        """Noise-free, unfiltered wrench on the gripper (MuJoCo reports the flange's pull, hence the sign)."""
        f = data.sensordata[self._force_adr:self._force_adr + 3]
        t = data.sensordata[self._torque_adr:self._torque_adr + 3]
        return -np.concatenate([f, t])

    def filter(self, mean_wrench: np.ndarray, dt_s: float) -> np.ndarray:
        """Advance the low-pass by ``dt_s`` with the wrench averaged over that interval."""
        alpha = 1.0 - np.exp(-2.0 * np.pi * self.cutoff_hz * dt_s)
        self._filtered = self._filtered + alpha * (mean_wrench - self._filtered)
        return self._filtered.copy()

    def measure(self, raw: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Readings for raw wrenches of shape (..., 6)."""
        return raw + self.bias + rng.normal(0.0, 1.0, raw.shape) * self._std - self.offset

    def tare(self, readings: np.ndarray) -> None:
        self.offset = self.offset + readings.reshape(-1, 6).mean(axis=0)
