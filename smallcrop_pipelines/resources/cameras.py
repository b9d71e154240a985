"""Stereo cameras as Dagster resources.

:class:`StereoCamera` is the interface the assets use; implementations are chosen by name per
environment from :data:`CAMERAS`:

* ``"sim"`` — :class:`SimulatedStereoCamera`: renders a ``scene.yaml`` (CONTRACTS.md §4) at the
  requested pose (RGB stereo pair, noisy depth, instance masks with per-image shuffled labels).
* ``"replay"`` — :class:`ReplayStereoCamera`: reads frame folders of a capture root
  (CONTRACTS.md §2–3).

A field driver plugs in behind the same interface. The renderer and the frame reader are
plain code (:mod:`smallcrop_pipelines.sim`, :mod:`smallcrop_pipelines.capture.frames`); this
module only holds the state (the loaded scene, the random generator) for one execution.
"""

from __future__ import annotations

import abc
import zlib
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

import dagster as dg
import numpy as np
from pydantic import PrivateAttr

from smallcrop_pipelines.capture.frames import Frame, load_frame
from smallcrop_pipelines.capture.layout import CaptureRef, discover_captures, find_capture
from smallcrop_pipelines.capture.rig import RIG_FILENAME, Rig, load_rig


@dataclass(frozen=True, eq=False)
class StereoCapture:
    """One stereo pair as a camera delivers it.

    Attributes:
        left, right: (H, W, 3) uint8 RGB.
        rig: the rig the pair was taken with.
        T_world_camera: (4, 4) pose of the left camera, or ``None`` when unknown.
        key: what identifies the capture (the frame's relative folder for replay; the caller's
            key for the simulator).
        depth_m: (H, W) float32 depth of the left camera, NaN = none (simulator only).
        instance_mask: (H, W) int32 instance labels, shuffled per image (simulator only).
        kind_mask: (H, W) uint8 kind codes of :data:`smallcrop_pipelines.sim.render.KIND_CODES`
            (simulator only).
        meta: free-form metadata (``meta.yaml`` for replay).
    """

    left: np.ndarray
    right: np.ndarray
    rig: Rig
    T_world_camera: np.ndarray | None
    key: str | None = None
    depth_m: np.ndarray | None = None
    instance_mask: np.ndarray | None = None
    kind_mask: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)


class StereoCamera(dg.ConfigurableResource, abc.ABC):
    """A stereo camera: its rig, and a capture at a pose (or of a recorded frame)."""

    @abc.abstractmethod
    def rig(self) -> Rig:
        """The camera's rig (rectified or not)."""

    @abc.abstractmethod
    def capture(self, pose: np.ndarray | None = None, key: str | None = None) -> StereoCapture:
        """Take (or fetch) one stereo pair.

        Args:
            pose: (4, 4) ``T_world_camera`` to capture from, for cameras that can be moved;
                ``None``: where the camera is.
            key: identifies the capture (required by cameras that replay recordings).
        """


def _pose(pose: np.ndarray) -> np.ndarray:
    T = np.asarray(pose, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"pose must be a finite (4, 4) T_world_camera (got shape {T.shape})")
    return T


class SimulatedStereoCamera(StereoCamera):
    """Renders a simulated scene (``scene.yaml``) from the requested pose.

    The scene is loaded (and its ray-casting structures built) once per execution, in
    :meth:`setup_for_execution` — or at first use outside Dagster. Each :meth:`capture` without a
    ``key`` draws from one random generator seeded with ``seed`` (so a fresh camera with the same
    seed repeats the same sequence); a capture with a ``key`` uses a generator seeded with
    ``(seed, crc32(key))`` and so does not depend on what was captured before (use keys under
    the multiprocess executor).
    """

    scene_dir: str
    seed: int = 0
    depth_noise: bool = True

    _scene: Any = PrivateAttr(default=None)
    _renderer: Any = PrivateAttr(default=None)
    _rng: Any = PrivateAttr(default=None)

    def setup_for_execution(self, context: dg.InitResourceContext) -> None:
        self._load()

    def _load(self) -> None:
        if self._renderer is None:
            from smallcrop_pipelines.sim.render import Renderer
            from smallcrop_pipelines.sim.scene import load_scene

            self._scene = load_scene(self.scene_dir)
            self._renderer = Renderer(self._scene)
            self._rng = np.random.default_rng(self.seed)

    @property
    def scene(self) -> Any:
        """The loaded :class:`~smallcrop_pipelines.sim.scene.Scene` (truth: not for pipelines)."""
        self._load()
        return self._scene

    def rig(self) -> Rig:
        self._load()
        return self._scene.camera.rig

    def render_view(self, pose: np.ndarray | None = None, key: str | None = None) -> Any:
        """The full :class:`~smallcrop_pipelines.sim.render.RenderedView`, including the truth
        ``label_to_id`` (for evaluation; pipelines use :meth:`capture`)."""
        self._load()
        T = self._scene.camera_start if pose is None else _pose(pose)
        rng = (
            self._rng if key is None else np.random.default_rng([self.seed, zlib.crc32(key.encode("utf-8"))])
        )
        return self._renderer.render(T, rng, depth_noise=self.depth_noise)

    def capture(self, pose: np.ndarray | None = None, key: str | None = None) -> StereoCapture:
        """Render the stereo pair at ``pose`` (default: the scene's ``camera_start``)."""
        view = self.render_view(pose, key)
        return StereoCapture(
            view.left,
            view.right,
            view.rig,
            view.T_world_camera,
            key,
            depth_m=view.depth_m,
            instance_mask=view.instance_mask,
            kind_mask=view.kind_mask,
            meta={"source": "simulated", "scene_dir": self.scene_dir},
        )


class ReplayStereoCamera(StereoCamera):
    """Reads recorded frames of a capture root (CONTRACTS.md §2–3); it cannot be moved."""

    root: str

    def rig(self) -> Rig:
        """The root's default rig (``ROOT/rig.yaml``); a frame's own rig is in :meth:`read`."""
        return load_rig(Path(self.root) / RIG_FILENAME)

    def _folder(self, relpath: str) -> Path:
        p = PurePosixPath(relpath)
        if not relpath or p.is_absolute() or ".." in p.parts:
            raise ValueError(f"relpath must be a frame folder relative to the capture root (got {relpath!r})")
        return Path(self.root) / p

    def read(self, relpath: str) -> Frame:
        """Read the frame folder ``ROOT/relpath`` (e.g. ``fruitlets/2021-05-18/c000``).

        Raises:
            ValueError: ``relpath`` is absolute or leaves the root.
            InputError: the frame is missing or invalid (naming the file and field).
        """
        return load_frame(self._folder(relpath), self.root)

    def capture(self, pose: np.ndarray | None = None, key: str | None = None) -> StereoCapture:
        """The recorded frame ``key`` (its relative folder); ``pose`` must be ``None``."""
        if pose is not None:
            raise ValueError("a replay camera cannot move: pose must be None")
        if key is None:
            raise ValueError("a replay camera needs key = the frame folder relative to the root")
        frame = self.read(key)
        return StereoCapture(
            frame.left, frame.right, frame.rig, frame.T_world_camera, key, meta=dict(frame.meta)
        )

    def captures(self) -> list[CaptureRef]:
        """The stereo captures under the root (CONTRACTS.md §3; seed-scan images excluded)."""
        refs, _ = discover_captures(self.root)
        return [r for r in refs if r.section != "seed_scans"]

    def locate(self, key: str) -> CaptureRef:
        """The capture of an opaque partition key (:func:`~smallcrop_pipelines.capture.layout.find_capture`)."""
        return find_capture(self.root, key)


#: Camera implementations by name, chosen per environment.
CAMERAS: dict[str, type[StereoCamera]] = {"sim": SimulatedStereoCamera, "replay": ReplayStereoCamera}
