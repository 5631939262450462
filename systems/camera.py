"""Point clouds from the simulated RGB-D camera.

:class:`CloudAcquisition` turns an ``RgbdSensor``'s colour, depth (and optionally label) images
into a coloured world-frame :class:`teleop_vf.field.cloud.PointCloud`: it back-projects every pixel with
the camera intrinsics (vectorised numpy), drops the background (non-finite depth), keeps only the
pixels of the wanted bodies (label image) and inside an optional crop box, adds seeded Gaussian
depth noise and optionally averages voxels. A 640 × 480 render costs tens of milliseconds, so it captures
once at initialisation and then at a low rate (1 Hz by default), and only then asks for images.
"""

from dataclasses import dataclass, field

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import BasicVector, LeafSystem
from pydrake.systems.sensors import (
    CameraInfo,
    ImageDepth32F,
    ImageLabel16I,
    ImageRgba8U,
)

from teleop_vf.field.cleaning import clean
from teleop_vf.field.cloud import PointCloud

__all__ = [
    "Capture",
    "CloudAcquisition",
    "CloudAcquisitionConfig",
    "back_project",
    "keep_occluded",
]


@dataclass
class CloudAcquisitionConfig:
    """How clouds are made from the camera's images (read with ``yaml_load_typed``)."""

    #: Seconds between captures after the first one (at initialisation).
    period: float = 1.0
    #: Standard deviation of the Gaussian noise added to each depth value, m (0: none).
    depth_noise_std: float = 0.0
    #: Seed of the depth noise; capture k uses the generator seeded with (seed, k).
    seed: int = 0
    #: Side of the voxels averaged into one point, m (0: keep every pixel).
    voxel_size: float = 0.0
    #: Keep only pixels of the scene's object (the bunny), by the camera's label image.
    segment_by_label: bool = True
    #: Where another body (the robot) now hides pixels of the object that an earlier capture
    #: saw, keep that view of them (needs ``segment_by_label``; the camera must not have moved):
    #: the scene is static, the robot is not, and a tool that hides the surface under itself
    #: must not punch a hole into the field there.
    keep_occluded: bool = True
    #: Optional world-frame crop box (both empty: no crop), m.
    crop_min: list[float] = field(default_factory=list)
    crop_max: list[float] = field(default_factory=list)


@dataclass(frozen=True)
class Capture:
    """One capture: the cloud and its number (0 before the first capture), and the object's
    noise-free depth (H·W, NaN off the object) and colours as this capture saw them or kept
    them, with the camera pose, for the next capture's occlusions."""

    cloud: PointCloud
    stamp: int
    surface_depth: np.ndarray | None = None
    surface_color: np.ndarray | None = None
    X_WC: RigidTransform | None = None


def keep_occluded(
    depth: np.ndarray,
    on_object: np.ndarray,
    previous_depth: np.ndarray,
    gap: float = 0.002,
) -> np.ndarray:
    """Pixels (H·W,) bool where the object, seen before at ``previous_depth`` (NaN: not seen),
    is now hidden: not on the object (``on_object`` false) and something lies in front of where
    it was, nearer by more than ``gap`` (m)."""
    with np.errstate(invalid="ignore"):
        return ~on_object & np.isfinite(previous_depth) & (depth < previous_depth - gap)


def pixel_rays(info: CameraInfo) -> np.ndarray:
    """(H·W, 2) per-pixel (x/z, y/z) in the camera frame (x right, y down, z forward)."""
    u, v = np.meshgrid(np.arange(info.width()), np.arange(info.height()))
    return np.column_stack(
        [
            ((u - info.center_x()) / info.focal_x()).ravel(),
            ((v - info.center_y()) / info.focal_y()).ravel(),
        ]
    )


def back_project(
    depth: np.ndarray, rays: np.ndarray, X_WC: RigidTransform
) -> tuple[np.ndarray, np.ndarray]:
    """World points of the pixels with finite, positive depth, and their flat pixel indices.

    ``depth`` (H·W,) along the optical axis, ``rays`` from :func:`pixel_rays`.
    """
    valid = np.flatnonzero(np.isfinite(depth) & (depth > 0))
    d = depth[valid]
    p_C = np.column_stack([rays[valid, 0] * d, rays[valid, 1] * d, d])
    R = X_WC.rotation().matrix()
    return p_C @ R.T + X_WC.translation(), valid


class CloudAcquisition(LeafSystem):
    """Coloured world-frame clouds from an RGB-D camera, captured at a low rate.

    Input ports: ``color_image`` (ImageRgba8U), ``depth_image`` (ImageDepth32F), ``camera_pose``
    (RigidTransform X_WB of the sensor body, e.g. the RgbdSensor's ``body_pose_in_world``) and,
    when ``keep_labels`` is given, ``label_image`` (ImageLabel16I).

    Output ports: ``point_cloud`` (abstract :class:`teleop_vf.field.cloud.PointCloud`, with the
    camera's position as viewpoint) and ``cloud_stamp`` (1: the number of the capture, 0 before
    the first).

    ``info`` are the depth camera's intrinsics and ``X_BD`` its pose in the sensor body; the
    colour image must be pixel-aligned with the depth image (same intrinsics and pose). With
    ``colors`` false the cloud has no colours and the colour image is never asked for, so it is
    not rendered (a colour render costs as much as the depth and label renders together).
    """

    def __init__(
        self,
        info: CameraInfo,
        X_BD: RigidTransform,
        config: CloudAcquisitionConfig | None = None,
        keep_labels: list[int] | None = None,
        colors: bool = True,
    ) -> None:
        super().__init__()
        self._colors = bool(colors)
        config = config or CloudAcquisitionConfig()
        if not config.period > 0:
            raise ValueError(f"the capture period must be positive, got {config.period}")
        if config.depth_noise_std < 0 or config.voxel_size < 0:
            raise ValueError("depth_noise_std and voxel_size must not be negative")
        if bool(config.crop_min) != bool(config.crop_max) or (
            config.crop_min and (len(config.crop_min) != 3 or len(config.crop_max) != 3)
        ):
            raise ValueError("crop_min and crop_max must both be 3 numbers, or both empty")
        self._config = config
        self._width, self._height = info.width(), info.height()
        self._rays = pixel_rays(info)
        self._X_BD = X_BD
        self._crop = (
            (np.asarray(config.crop_min, float), np.asarray(config.crop_max, float))
            if config.crop_min
            else None
        )
        self._keep_labels = None if keep_labels is None else np.asarray(keep_labels, np.int64)

        self._color = self.DeclareAbstractInputPort(
            "color_image", AbstractValue.Make(ImageRgba8U())
        )
        self._depth = self.DeclareAbstractInputPort(
            "depth_image", AbstractValue.Make(ImageDepth32F())
        )
        self._pose = self.DeclareAbstractInputPort(
            "camera_pose", AbstractValue.Make(RigidTransform())
        )
        self._label = (
            None
            if self._keep_labels is None
            else self.DeclareAbstractInputPort("label_image", AbstractValue.Make(ImageLabel16I()))
        )

        empty = Capture(PointCloud(np.zeros((0, 3))), 0)
        self._capture = self.DeclareAbstractState(AbstractValue.Make(empty))
        self.DeclareInitializationUnrestrictedUpdateEvent(self._take)
        self.DeclarePeriodicUnrestrictedUpdateEvent(config.period, config.period, self._take)

        stored = {self.abstract_state_ticket(self._capture)}
        self.DeclareAbstractOutputPort(
            "point_cloud",
            lambda: AbstractValue.Make(empty.cloud),
            self.CalcPointCloud,
            prerequisites_of_calc=stored,
        )
        self.DeclareVectorOutputPort(
            "cloud_stamp", 1, self.CalcCloudStamp, prerequisites_of_calc=stored
        )

    def _take(self, context, state) -> None:
        previous = context.get_abstract_state(self._capture).get_value()
        capture = self.take(context, previous.stamp + 1, previous)
        state.get_mutable_abstract_state(self._capture).set_value(capture)

    def capture(self, context, stamp: int = 1) -> PointCloud:
        """Render now and build the cloud (the noise of capture number ``stamp``)."""
        return self.take(context, stamp).cloud

    def take(self, context, stamp: int = 1, previous: Capture | None = None) -> Capture:
        """:meth:`capture`, and with the ``previous`` capture, object pixels that another body
        now hides keep their earlier view (:attr:`CloudAcquisitionConfig.keep_occluded`)."""
        config = self._config
        depth, color, labels = self.images(context)
        depth = np.array(depth, dtype=np.float64).reshape(-1)
        if depth.size != self._width * self._height or (
            color is not None and color.shape[:2] != (self._height, self._width)
        ):
            raise ValueError("the colour and depth images do not match the camera intrinsics")
        color = None if color is None else color.reshape(-1, color.shape[2])[:, :3].copy()
        keep = np.isfinite(depth) & (depth > 0)
        if labels is not None:
            labels = labels.reshape(-1)
            if len(self._keep_labels) == 1:  # (one comparison: np.isin sorts the image)
                keep &= labels == self._keep_labels[0]
            else:
                keep &= np.isin(labels, self._keep_labels)
        X_WC = self._pose.Eval(context) @ self._X_BD
        if (
            config.keep_occluded
            and self._label is not None
            and previous is not None
            and previous.surface_depth is not None
            and previous.X_WC.IsNearlyEqualTo(X_WC, 1e-9)
        ):
            hidden = keep_occluded(depth, keep, previous.surface_depth)
            depth[hidden] = previous.surface_depth[hidden]
            if color is not None and previous.surface_color is not None:
                color[hidden] = previous.surface_color[hidden]
            keep |= hidden
        depth[~keep] = np.nan
        surface_depth = depth.copy()
        if config.depth_noise_std > 0:
            # Noise on the kept pixels only (a tenth of the image or less), in pixel order.
            rng = np.random.default_rng((config.seed, stamp))
            kept = np.flatnonzero(keep)
            depth[kept] += rng.normal(0.0, config.depth_noise_std, len(kept))
        points, pixels = back_project(depth, self._rays, X_WC)
        colors = None if color is None else color[pixels]
        if self._crop is not None:
            inside = np.all((points >= self._crop[0]) & (points <= self._crop[1]), axis=1)
            points = points[inside]
            colors = None if colors is None else colors[inside]
        cloud = PointCloud(points, colors, viewpoint=X_WC.translation())
        if config.voxel_size > 0 and len(cloud.points):
            cloud, _ = clean(cloud, voxel_size=config.voxel_size)
        return Capture(cloud, stamp, surface_depth, color, X_WC)

    def images(self, context) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """The camera's depth, colour (None without ``colors``) and label (None without
        ``keep_labels``) images now, as arrays: evaluating them renders (Drake's engine)."""
        depth = self._depth.Eval(context).data
        color = self._color.Eval(context).data if self._colors else None
        labels = None if self._label is None else self._label.Eval(context).data
        return depth, color, labels

    def CalcPointCloud(self, context, output: AbstractValue) -> None:
        output.set_value(context.get_abstract_state(self._capture).get_value().cloud)

    def CalcCloudStamp(self, context, output: BasicVector) -> None:
        output.SetAtIndex(0, context.get_abstract_state(self._capture).get_value().stamp)
