"""ManyDepth (Watson et al., CVPR 2021): self-supervised multi-frame monocular depth, from Rust,
without PyTorch. Loads the authors' checkpoints and gives their depth."""

import os
from typing import Literal, Optional, Sequence, Tuple, Union, overload

import numpy as np
import numpy.typing as npt

__version__: str

Frame = Union[str, "os.PathLike[str]", npt.NDArray[np.uint8]]
"""An image path, or an (H, W, 3) uint8 array of any size (resized as the published demo does)."""

Intrinsics = Union[npt.ArrayLike, Sequence[Sequence[float]]]
"""The published 3x3 intrinsics, normalised by the image width (row 0) and height (row 1)."""

Mode = Literal["multi", "mono", "static"]
"""How the cost volume is built: from the previous frame, not at all, or from the frame itself."""

class ManyDepthError(Exception):
    """Base class of every manydepth_rs error."""

    path: Optional[str]
    """The file concerned, where there is one."""
    problem: str
    """What is wrong."""

class CheckpointError(ManyDepthError, OSError):
    """A model folder or one of its network files is missing, unreadable or of the wrong shape,
    or a named model cannot be fetched."""

class ImageError(ManyDepthError, OSError):
    """An image file cannot be read or decoded."""

class IntrinsicsError(ManyDepthError, ValueError):
    """The intrinsics do not describe a camera (not finite, singular, or not normalised)."""

class InputShapeError(ManyDepthError, ValueError):
    """An input has a shape the model cannot take, or two frames of a pair differ in size."""

class DeviceError(ManyDepthError):
    """A device name is not understood, its backend is not compiled in, or it cannot be opened."""

class InvalidValueError(ManyDepthError, ValueError):
    """A value is outside the range the model accepts."""

class FileError(ManyDepthError, OSError):
    """A file or folder cannot be read or written."""

class Prediction:
    """One prediction: float32 maps at the network's resolution (or `resize_to`)."""

    @property
    def disparity(self) -> npt.NDArray[np.float32]:
        """The sigmoid disparity (H, W) in [0, 1], as the published code's `disp0`."""
    @property
    def depth(self) -> npt.NDArray[np.float32]:
        """Depth (H, W) in [0.1, 100], network units (scale it for metres)."""
    @property
    def pose(self) -> Optional[npt.NDArray[np.float32]]:
        """The estimated 4x4 transform from the current camera into the previous one (None in mono mode)."""
    @property
    def lowest_cost(self) -> npt.NDArray[np.float32]:
        """The disparity of each pixel's lowest-cost depth plane (H/4, W/4)."""
    @property
    def mode(self) -> Mode:
        """The mode the cost volume was built in: "multi", "mono" or "static"."""

class Stream:
    """Online depth for a video (see `Model.stream`)."""

    def push(
        self,
        frame: Frame,
        mode: Optional[Mode] = None,
        resize_to: Optional[Tuple[int, int]] = None,
    ) -> Prediction:
        """Predicts the next frame; `mode` overrides multi-frame matching for this frame. The first
        frame, and the first after `reset()`, are predicted in mono mode."""
    def reset(self) -> None:
        """Forgets the past (a cut in the video): the next frame is predicted in mono mode."""

class Model:
    """A ManyDepth model: the multi-frame depth network, the pose network and, where the folder
    has them, the single-frame teacher."""

    @staticmethod
    def load(path: Union[str, "os.PathLike[str]"], device: str = "cpu", teacher: bool = False) -> "Model":
        """Loads a model folder (the official `.pth` files or this project's safetensors; a folder
        without the pose network predicts in mono mode only) or one of the authors' models by
        name ("KITTI_MR_640_192", "KITTI_HR_1024_320", "CityScapes_512_192"), fetched into the
        cache on first use. `teacher`: also load the
        single-frame teacher. `device`: "cpu", "cuda[:N]", "wgpu[:N]" or "vulkan"."""
    @property
    def height(self) -> int:
        """Input height in pixels."""
    @property
    def width(self) -> int:
        """Input width in pixels."""
    @property
    def num_layers(self) -> int:
        """ResNet depth of the encoders (18, 34, 50, 101 or 152)."""
    @property
    def num_depth_bins(self) -> int:
        """Planes of the cost volume."""
    @property
    def min_depth_bin(self) -> float:
        """The learned depth of the cost volume's nearest plane."""
    @property
    def max_depth_bin(self) -> float:
        """The learned depth of its farthest plane."""
    @property
    def has_teacher(self) -> bool:
        """Whether the single-frame teacher was loaded."""
    @property
    def device(self) -> str:
        """The device the networks run on."""
    @overload
    def predict(
        self,
        target: Frame,
        source: Optional[Frame] = None,
        *,
        intrinsics: Intrinsics,
        mode: Optional[Mode] = None,
        resize_to: Optional[Tuple[int, int]] = None,
    ) -> Prediction: ...
    @overload
    def predict(
        self,
        target: list[Frame],
        source: Optional[list[Frame]] = None,
        *,
        intrinsics: Intrinsics,
        mode: Optional[Mode] = None,
        resize_to: Optional[Tuple[int, int]] = None,
    ) -> list[Prediction]: ...
    def stream(self, intrinsics: Intrinsics, stride: int = 1, matching_frames: int = 1) -> Stream:
        """An online stream over the frames of one camera: each pushed frame is matched against
        the one `stride` frames before it, whose features the stream kept."""

def colorize(disparity: npt.NDArray[np.float32]) -> npt.NDArray[np.uint8]:
    """The colours `manydepth infer` writes for a disparity map (magma from its minimum to its
    95th percentile), as an (H, W, 3) uint8 array."""

def point_cloud(
    depth: npt.NDArray[np.float32],
    intrinsics: Intrinsics,
    max_depth: float = float("inf"),
) -> npt.NDArray[np.float32]:
    """The camera points (N, 3) of the pixels of an (H, W) depth map with depth in
    (0, max_depth], back-projected with the normalised intrinsics."""
