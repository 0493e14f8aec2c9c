"""Weakly supervised localisation of the object (stage 1) and of the hand (stage 2) in pixels.

Both detectors turn an error image into a position the same way (:func:`locate_peak`), the paper's
"kernel density estimator on the error image, position at the maximal probability" (§III-C, D):

* :class:`AnomalyDetector`: error = |I - AE(I)| with the object-free autoencoder (object = anomaly).
* :class:`DifferenceDetector`: error = |I_before - I_after| around the pre-defined finger move.

Pixel convention (shared with the env's ``privileged`` data): a position is (x, y) = (column, row)
in pixels; the centre of pixel (row i, column j) is at (j, i).

Outputs per camera: a position float32 (2,) and a confidence float32 (1,) in [0, 1]. The
confidence says how much error is concentrated at the peak, relative to ``reference_mass``: an
image without object (or a finger move that changed nothing visible) still has an argmax, but
it comes with a low confidence instead of as a sure detection. For the difference detector
"nothing changed" is exactly 0; for the anomaly detector the floor is the autoencoder's own
residual on object-free scenes, which ``recipes/pretrain_autoencoder.py`` measures and stores
in the artifact's metrics (``object_free_peak_mass_*``) and ``reference_mass`` sits above.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple, Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from torchrl.data import Bounded, Composite
from torchrl.envs.transforms import Transform

from stagewise_trl.checks import check_bool, check_int, check_keys, check_real, torchrl_keys
from stagewise_trl.models.autoencoder import ConvAutoencoder, load_autoencoder, to_float_image
from stagewise_trl.transforms._offline import (
    require_keys,
    require_shape,
    require_spec_keys,
    write_root_and_next,
)

__all__ = ["Peak", "opening", "kde_density", "locate_peak", "AnomalyDetector", "DifferenceDetector"]


class Peak(NamedTuple):
    position: torch.Tensor    # (..., 2) float, (x=col, y=row)
    confidence: torch.Tensor  # (..., 1) in [0, 1]
    mass: torch.Tensor        # (..., 1) error summed around ``position`` with kernel weights (1 at the peak)


def _kernel_1d(n: int, bandwidth: float, device, dtype) -> torch.Tensor:
    i = torch.arange(n, device=device, dtype=dtype)
    return torch.exp(-0.5 * ((i[:, None] - i[None, :]) / bandwidth) ** 2)


def kde_density(error_map: torch.Tensor, bandwidth: float = 2.0) -> torch.Tensor:
    """Gaussian KDE of pixel positions weighted by ``error_map`` (..., H, W), at every pixel centre.

    Computed exactly as K_rows @ E @ K_cols (no kernel truncation; pixels outside the image carry
    no weight) and divided by the kernel's area 2*pi*h^2, so the value is the kernel-weighted mean
    error around each pixel (same units as the error map).
    """
    e = error_map if error_map.is_floating_point() else error_map.float()
    h, w = e.shape[-2:]
    ky = _kernel_1d(h, bandwidth, e.device, e.dtype)
    kx = _kernel_1d(w, bandwidth, e.device, e.dtype)
    return (ky @ e @ kx) / (2.0 * math.pi * bandwidth ** 2)


def opening(error_map: torch.Tensor, radius: int) -> torch.Tensor:
    """Grey-level morphological opening of (..., H, W) with a (2r+1)^2 square; ``radius`` 0: identity.

    Erosion (min filter) then dilation (max filter): removes error structures thinner than 2r+1
    pixels, such as the lines a blurry autoencoder leaves along every edge of the scene, and gives
    blobs wider than that back their full extent (so a symmetric blob stays centred where it was).
    Pixels outside the image take part in neither.
    """
    if radius <= 0:
        return error_map
    h, w = error_map.shape[-2:]
    x = error_map.reshape(-1, h, w)
    # a square's max is the max over its rows of the max over its columns, exactly; padding with -inf
    # keeps the outside from winning the min (on -x) or the max. Elementwise maxima of shifted views
    # give the same values to the bit as max_pool2d, which is ~10x slower on these small maps
    x = -_max_filter(-x, radius)
    x = _max_filter(x, radius)
    return x.reshape(error_map.shape)


def _max_filter(x: torch.Tensor, radius: int) -> torch.Tensor:
    """Max over the (2r+1)^2 square around each pixel of (N, H, W): one 1-D pass per axis."""
    return _max_along(_max_along(x, radius, -1), radius, -2)


def _max_along(x: torch.Tensor, radius: int, dim: int) -> torch.Tensor:
    """Max over the 2r+1 neighbours along ``dim`` (outside the map: -inf)."""
    n = x.shape[dim]
    pad = (radius, radius) if dim == -1 else (0, 0, radius, radius)
    padded = F.pad(x, pad, value=-math.inf)
    out = padded.narrow(dim, 0, n)
    for shift in range(1, 2 * radius + 1):
        out = torch.maximum(out, padded.narrow(dim, shift, n))
    return out


def _check_peak_options(bandwidth: float, iterations: int, reference_mass: float) -> tuple[float, int, float]:
    # a NaN passes `bandwidth <= 0` (False) and gives NaN positions: check type and finiteness too
    return (check_real("bandwidth", bandwidth, gt=0.0, note="the kernel std in pixels"), check_int("iterations", iterations, 0),
            check_real("reference_mass", reference_mass, gt=0.0))


# Our choice: mean-shift stops once no map's estimate moves more than this (px) in a step; the
# detectors are tested to 0.1 px, and the climb near a mode shrinks its steps geometrically.
PEAK_TOLERANCE = 1e-4


def locate_peak(error_map: torch.Tensor, bandwidth: float = 2.0, iterations: int = 20,
                reference_mass: float = 4.0, tolerance: float = PEAK_TOLERANCE) -> Peak:
    """Mode of the error-weighted Gaussian KDE, with sub-pixel precision, and a confidence.

    1. density on the pixel grid (:func:`kde_density`), argmax = integer start;
    2. mean-shift iterations x <- sum_j e_j K(p_j - x) p_j / sum_j e_j K(p_j - x), which climb to the
       mode of the *continuous* KDE (for a symmetric blob: its centre, independently of the grid);
       at most ``iterations``; a map stops after its first step below ``tolerance`` pixels;
    3. mass = sum_j e_j K(p_j - mode) with K = 1 at 0: the error concentrated at the mode, in
       "pixels fully changed" (a blob much smaller than the kernel counts its whole error, so the
       value hardly depends on the bandwidth; diffuse noise grows with bandwidth^2);
       confidence = mass^2 / (mass^2 + reference_mass^2), 0.5 at ``reference_mass``.

    The kernel is separable, so one step is two batched matrix products: the map against the
    column weights (and the column-weighted columns), then the row weights (and row-weighted rows)
    against that. ``error_map``: (..., H, W), non-negative. Returns :class:`Peak` with leading dims kept.
    """
    bandwidth, iterations, reference_mass = _check_peak_options(bandwidth, iterations, reference_mass)
    tolerance = check_real("tolerance", tolerance, ge=0.0, note="pixels")
    e = error_map if error_map.is_floating_point() else error_map.float()
    lead, (h, w) = e.shape[:-2], e.shape[-2:]
    e = e.reshape(-1, h, w).clamp_min(0)
    dens = kde_density(e, bandwidth)
    idx = dens.flatten(1).argmax(1)
    pos = torch.stack([idx % w, torch.div(idx, w, rounding_mode="floor")], -1).to(e.dtype)  # (N, 2): x, y
    cols = torch.arange(w, device=e.device, dtype=e.dtype)
    rows = torch.arange(h, device=e.device, dtype=e.dtype)
    col_basis = torch.stack([torch.ones_like(cols), cols], -1)[None]       # (1, W, 2): 1, x
    row_basis = torch.stack([torch.ones_like(rows), rows], 0)[None]        # (1, 2, H): 1, y
    tiny = torch.finfo(e.dtype).tiny
    scale = -0.5 / bandwidth ** 2

    def moments(pos):
        """(N, 2, 2) kernel-weighted [[mass, sum x], [sum y, sum xy]] around ``pos``."""
        weights = torch.exp(scale * torch.cat([cols - pos[:, :1], rows - pos[:, 1:]], 1).square())
        wx, wy = weights[:, :w, None] * col_basis, weights[:, None, w:] * row_basis
        return torch.bmm(wy, torch.bmm(e, wx))

    # a map stops climbing after its own first step below the tolerance: its result does not depend
    # on the other maps of the batch (an env step and a replay batch give the same positions)
    climbing = torch.ones(pos.shape[0], 1, dtype=torch.bool, device=e.device)
    for _ in range(iterations):
        m = moments(pos)
        mass = m[:, :1, 0]                                                  # (N, 1)
        centre = torch.stack([m[:, 0, 1], m[:, 1, 0]], -1) / mass.clamp_min(tiny)
        new = torch.where(climbing & (mass > tiny), centre, pos)            # all-zero map: keep the argmax start
        climbing = climbing & ((new - pos).abs().amax(1, keepdim=True) > tolerance)
        pos = new
        if not bool(climbing.any()):
            break
    mass = moments(pos)[:, 0, 0]
    conf = mass ** 2 / (mass ** 2 + reference_mass ** 2)
    return Peak(pos.reshape(*lead, 2), conf.reshape(*lead, 1), mass.reshape(*lead, 1))


class _PeakDetector(Transform):
    """Shared plumbing: error maps per camera -> :func:`locate_peak` -> position/confidence keys.

    Works in a ``TransformedEnv`` (``_call`` on step, ``_reset`` at reset) and on any TensorDict
    via ``forward`` (replay-buffer batches: the root keys and, when present, the nested "next" keys).
    """

    def __init__(self, camera_inputs: Sequence[Sequence[str]], position_keys: Sequence[str],
                 confidence_keys: Sequence[str], *, bandwidth: float, iterations: int,
                 reference_mass: float, opening_radius: int, channels_last: bool):
        # the subclasses check their input keys (by their argument names) before they pair them up
        camera_inputs = [tuple(c) for c in camera_inputs]
        position_keys = check_keys("position_keys", position_keys)
        confidence_keys = check_keys("confidence_keys", confidence_keys)
        if not (len(camera_inputs) == len(position_keys) == len(confidence_keys)) or not camera_inputs:
            raise ValueError(f"one position and one confidence key per camera: got {len(camera_inputs)} cameras, "
                             f"{len(position_keys)} position keys, {len(confidence_keys)} confidence keys")
        options = _check_peak_options(bandwidth, iterations, reference_mass)
        opening_radius = check_int("opening_radius", opening_radius, 0)
        channels_last = check_bool("channels_last", channels_last)
        in_keys = [k for cam in camera_inputs for k in cam]
        super().__init__(in_keys=in_keys, out_keys=position_keys + confidence_keys)
        self.camera_inputs = camera_inputs
        self.position_keys = position_keys
        self.confidence_keys = confidence_keys
        self.bandwidth, self.iterations, self.reference_mass = options
        self.opening_radius = opening_radius
        self.channels_last = channels_last

    # -- subclass hook -------------------------------------------------------------------------
    def error_maps(self, tensordict: TensorDictBase) -> torch.Tensor:
        """(*batch, n_cameras, H, W) non-negative error images read from ``tensordict``."""
        raise NotImplementedError

    def _check_image_size(self, h: int, w: int) -> None:
        """Subclasses that depend on a fixed size (the autoencoder) raise here."""

    # -- detection ----------------------------------------------------------------------------
    def _image_hw(self, shape: torch.Size) -> tuple[int, int]:
        return (shape[-3], shape[-2]) if self.channels_last else (shape[-2], shape[-1])

    def filtered_error_maps(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The error maps the KDE sees (after the optional morphological opening)."""
        return opening(self.error_maps(tensordict), self.opening_radius)

    def detect(self, tensordict: TensorDictBase) -> Peak:
        """Run the detector on ``tensordict`` (inputs at its root); (*batch, n_cameras, ...) outputs."""
        return locate_peak(self.filtered_error_maps(tensordict), self.bandwidth, self.iterations,
                           self.reference_mass)

    def set_container(self, container) -> None:
        super().set_container(container)
        # TorchRL builds a TransformedEnv's specs lazily, so an env without our inputs (or with
        # images of the wrong size) would fail only at its first reset, deep in the model: run the
        # spec checks as soon as the env is known.
        try:
            parent = self.parent  # None while we sit in a Compose that is in no env yet
            spec = None if parent is None else parent.observation_spec.clone()
        except Exception:  # e.g. a lazy transform before us: transform_observation_spec checks later
            spec = None
        finally:
            self.empty_cache()  # TorchRL refuses a new container while a parent is cached
        if spec is not None:
            self.transform_observation_spec(spec)

    #: the channels an image must have (None: any number)
    image_channels: int | None = 3

    def _check_images(self, tensordict: TensorDictBase) -> None:
        """(*batch, H, W, C) images (channels first: (*batch, C, H, W)), all cameras' inputs alike.

        A replay batch's shapes are not checked by the spec; a wrong one would fail deep inside
        (an ``IndexError`` in ``movedim``, a broadcast between before and after) without naming the key.
        """
        c = "C" if self.image_channels is None else self.image_channels
        first = require_shape(tensordict, self.in_keys[0], ("H", "W", c) if self.channels_last else (c, "H", "W"),
                              self._what)
        for key in self.in_keys[1:]:
            require_shape(tensordict, key, (), self._what, lead=first.shape, like=self.in_keys[0])

    def _write(self, tensordict: TensorDictBase) -> TensorDictBase:
        require_keys(tensordict, self.in_keys, self._what)
        self._check_images(tensordict)
        peak = self.detect(tensordict)
        for cam, (pk, ck) in enumerate(zip(self.position_keys, self.confidence_keys, strict=True)):
            tensordict.set(pk, peak.position[..., cam, :].float())
            tensordict.set(ck, peak.confidence[..., cam, :].float())
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._write(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        # the base _reset does not call _call: without this the keys are missing after reset
        return self._write(tensordict_reset)

    #: appended to the missing-key error: which envs provide the inputs (subclasses set it)
    input_hint: str = ""

    @property
    def _what(self) -> str:
        return f"{type(self).__name__}{f' ({self.input_hint})' if self.input_hint else ''}"

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return write_root_and_next(tensordict, self.in_keys, self._write, root=True, what=self._what)

    # -- specs --------------------------------------------------------------------------------
    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        require_spec_keys(observation_spec, self.in_keys, self._what)
        batch = tuple(observation_spec.shape)
        for cam, (pk, ck) in enumerate(zip(self.position_keys, self.confidence_keys, strict=True)):
            src = observation_spec[self.camera_inputs[cam][0]]
            h, w = self._image_hw(src.shape)
            self._check_image_size(h, w)
            for other in self.camera_inputs[cam][1:]:
                if self._image_hw(observation_spec[other].shape) != (h, w):
                    raise ValueError(f"{type(self).__name__}: {other!r} has another image size than "
                                     f"{self.camera_inputs[cam][0]!r}")
            high = torch.tensor([w - 1.0, h - 1.0], device=src.device).expand(*batch, 2)
            observation_spec[pk] = Bounded(low=torch.zeros_like(high), high=high.clone(), shape=(*batch, 2),
                                           dtype=torch.float32, device=src.device)
            observation_spec[ck] = Bounded(low=0.0, high=1.0, shape=(*batch, 1), dtype=torch.float32,
                                           device=src.device)
        return observation_spec

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(cameras={self.camera_inputs}, out={self.out_keys}, "
                f"bandwidth={self.bandwidth}, reference_mass={self.reference_mass})")


UNCALIBRATED_REFERENCE_MASS = 6.0


def _output_keys(owner: str, out_keys, position_keys, confidence_keys, default_positions, default_confidences):
    """A detector's outputs from TorchRL's ``out_keys=[*position_keys, *confidence_keys]`` or by name."""
    if out_keys is None:
        return position_keys, confidence_keys
    return tuple(torchrl_keys(owner, "out_keys", out_keys,
                              [("position_keys", list(position_keys), list(default_positions)),
                               ("confidence_keys", list(confidence_keys), list(default_confidences))]))


class AnomalyDetector(_PeakDetector):
    """Object position per camera as the anomaly of the object-free autoencoder (paper §III-C).

    Args:
        autoencoder: a :class:`ConvAutoencoder` (frozen here) or the path of its artifact.
        in_keys: uint8 (*, H, W, 3) images, one per camera.
        position_keys / confidence_keys: outputs, float32 (2,) (x=col, y=row) / (1,) in [0, 1].
        bandwidth: Gaussian kernel std in pixels (our choice, for 64x64: about the radius of a small
            object; scale it with the image size).
        iterations: mean-shift refinement steps (our choice).
        reference_mass: concentrated error (see :func:`locate_peak`; RGB-summed, in "pixels fully
            changed") at which the confidence is 0.5. ``None`` (default): the autoencoder's own
            calibration, a quantile (0.95 by default) of its peak mass on held-out object-free
            scenes (:meth:`calibrate`, run by ``recipes/pretrain_autoencoder.py``), so that share of
            empty views comes out unsure whatever the autoencoder's quality; an uncalibrated one falls
            back to ``UNCALIBRATED_REFERENCE_MASS`` (our choice: a well-trained 64×64 autoencoder
            peaks at 3.8 (median) / 5.6 (p90) on empty views, visible objects at ≥ 9 in 90 %).
        opening_radius: grey morphological opening of the error map before the KDE (our choice,
            1 = 3x3 square; 0 = the paper's plain |I - AE(I)|): a blurry autoencoder leaves 1-2 px
            wide error lines along every edge of the scene, an object is a blob of >= 4 px.
        out_keys: TorchRL's spelling of the outputs: ``[*position_keys, *confidence_keys]``.

    Examples:
        >>> from stagewise_trl.models import ConvAutoencoder
        >>> from stagewise_trl.tasks import make_env
        >>> from torchrl.envs import TransformedEnv
        >>> env = TransformedEnv(make_env("object_fixation", num_envs=2, image_size=32),
        ...                      AnomalyDetector(ConvAutoencoder(image_size=32)))
        >>> env.reset()["object_px_left"].shape  # (x, y) pixels per robot
        torch.Size([2, 2])
    """

    input_hint = "camera images: the fixation envs render them, touch with render=True"

    def __init__(self, autoencoder: ConvAutoencoder | str | Path,
                 in_keys: Sequence[str] = ("pixels_left", "pixels_right"),
                 position_keys: Sequence[str] = ("object_px_left", "object_px_right"),
                 confidence_keys: Sequence[str] = ("object_conf_left", "object_conf_right"), *,
                 bandwidth: float = 2.5, iterations: int = 20, reference_mass: float | None = None,
                 opening_radius: int = 1, channels_last: bool = True, out_keys: Sequence[str] | None = None):
        position_keys, confidence_keys = _output_keys("AnomalyDetector", out_keys, position_keys, confidence_keys,
                                                      ("object_px_left", "object_px_right"),
                                                      ("object_conf_left", "object_conf_right"))
        if isinstance(autoencoder, (str, Path)):
            autoencoder = load_autoencoder(autoencoder)
        elif not isinstance(autoencoder, ConvAutoencoder):
            raise TypeError(f"autoencoder must be a ConvAutoencoder or the path of its artifact, "
                            f"got {type(autoencoder).__name__}")
        in_keys = check_keys("in_keys", in_keys)
        if reference_mass is None:
            calibrated = float(autoencoder.object_free_peak_mass)
            reference_mass = calibrated if math.isfinite(calibrated) else UNCALIBRATED_REFERENCE_MASS
        super().__init__([(k,) for k in in_keys], position_keys, confidence_keys, bandwidth=bandwidth,
                         iterations=iterations, reference_mass=reference_mass, opening_radius=opening_radius,
                         channels_last=channels_last)
        self.autoencoder = autoencoder.eval().requires_grad_(False)

    @torch.no_grad()
    def peak_masses(self, images: torch.Tensor) -> torch.Tensor:
        """Peak error mass of each image (..., H, W, 3), exactly as this detector measures it."""
        errors = opening(self.autoencoder.reconstruction_error(images, channels_last=self.channels_last),
                         self.opening_radius)
        return locate_peak(errors, self.bandwidth, self.iterations, self.reference_mass).mass.flatten()

    @classmethod
    def calibrate(cls, autoencoder: ConvAutoencoder, object_free_images: torch.Tensor,
                  quantile: float = 0.99, **detector_kwargs) -> torch.Tensor:
        """Store in ``autoencoder`` the ``quantile`` of its peak mass on object-free images.

        Detectors built on it afterwards with ``reference_mass=None`` put confidence 0.5 there.
        Returns the peak mass of every image.
        """
        detector = cls(autoencoder, in_keys=("pixels",), position_keys=("px",), confidence_keys=("conf",),
                       reference_mass=UNCALIBRATED_REFERENCE_MASS, **detector_kwargs)
        masses = torch.cat([detector.peak_masses(chunk) for chunk in object_free_images.split(256)])
        autoencoder.object_free_peak_mass.fill_(float(masses.quantile(quantile)))
        return masses

    def _check_image_size(self, h: int, w: int) -> None:
        s = self.autoencoder.image_size
        if (h, w) != (s, s):
            raise ValueError(f"AnomalyDetector: the autoencoder was trained on {s}x{s} images but the "
                             f"images are {h}x{w} (H x W)")

    @torch.no_grad()
    def error_maps(self, tensordict: TensorDictBase) -> torch.Tensor:
        imgs = torch.stack([tensordict.get(cam[0]) for cam in self.camera_inputs], -4)
        self._check_image_size(*self._image_hw(imgs.shape))
        dev = next(self.autoencoder.parameters()).device
        # stack cameras so that one autoencoder call serves both
        return self.autoencoder.reconstruction_error(imgs.to(dev), channels_last=self.channels_last)


class DifferenceDetector(_PeakDetector):
    """Hand position per camera from |I_before - I_after| around the finger move (paper §III-D).

    Args:
        before_keys / after_keys: uint8 (*, H, W, 3) images before / after the finger move.
        position_keys / confidence_keys: outputs, float32 (2,) / (1,).
        bandwidth: Gaussian kernel std in pixels (our choice, for 64x64: about the hand's size in
            the image, so the separate finger blobs merge into one hand estimate instead of the mode
            sitting on one finger; scale it with the image size).
        iterations: as for :class:`AnomalyDetector`.
        reference_mass: concentrated difference at which the confidence is 0.5 (our choice: 1, one
            pixel fully changed; the renders are deterministic, so nothing but the fingers changes
            and a visible finger move measures >= 3.5 at 64x64).
        opening_radius: as for :class:`AnomalyDetector`, default 0: fingers are only 1-2 px wide.
        in_keys / out_keys: TorchRL's spelling: ``[*before_keys, *after_keys]`` /
            ``[*position_keys, *confidence_keys]``.

    Examples:
        >>> from stagewise_trl.tasks import make_env
        >>> from torchrl.envs import TransformedEnv
        >>> env = TransformedEnv(make_env("hand_fixation", num_envs=2, image_size=32), DifferenceDetector(bandwidth=3.0))
        >>> env.reset()["hand_conf_right"].shape
        torch.Size([2, 1])
    """

    input_hint = "images before and after the finger move: the hand_fixation env renders them"
    image_channels = None  # |before - after| is summed over whatever channels there are

    def __init__(self, before_keys: Sequence[str] = ("pixels_left", "pixels_right"),
                 after_keys: Sequence[str] = ("pixels_left_after", "pixels_right_after"),
                 position_keys: Sequence[str] = ("hand_px_left", "hand_px_right"),
                 confidence_keys: Sequence[str] = ("hand_conf_left", "hand_conf_right"), *,
                 bandwidth: float = 6.0, iterations: int = 20, reference_mass: float = 1.0,
                 opening_radius: int = 0, channels_last: bool = True, in_keys: Sequence[str] | None = None,
                 out_keys: Sequence[str] | None = None):
        position_keys, confidence_keys = _output_keys("DifferenceDetector", out_keys, position_keys, confidence_keys,
                                                      ("hand_px_left", "hand_px_right"),
                                                      ("hand_conf_left", "hand_conf_right"))
        if in_keys is not None:  # TorchRL's spelling: the 'before' images, then the 'after' ones
            before_keys, after_keys = torchrl_keys(
                "DifferenceDetector", "in_keys", in_keys,
                [("before_keys", list(before_keys), ["pixels_left", "pixels_right"]),
                 ("after_keys", list(after_keys), ["pixels_left_after", "pixels_right_after"])])
        before_keys, after_keys = check_keys("before_keys", before_keys), check_keys("after_keys", after_keys)
        if len(before_keys) != len(after_keys):
            raise ValueError(f"one 'after' key per 'before' key: {before_keys} vs {after_keys}")
        super().__init__(list(zip(before_keys, after_keys, strict=True)), position_keys, confidence_keys,
                         bandwidth=bandwidth, iterations=iterations, reference_mass=reference_mass,
                         opening_radius=opening_radius, channels_last=channels_last)

    @torch.no_grad()
    def error_maps(self, tensordict: TensorDictBase) -> torch.Tensor:
        maps = []
        for before, after in self.camera_inputs:
            a = to_float_image(tensordict.get(before), self.channels_last)
            b = to_float_image(tensordict.get(after), self.channels_last)
            maps.append((a - b).abs().sum(-3))
        return torch.stack(maps, -3)
