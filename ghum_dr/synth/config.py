"""The synthetic dataset configuration: what is randomised per sample, and within which ranges.

A config is a tree of small dataclasses with defaults; a file (TOML or JSON) or a dict only
names what it changes. Unknown keys, wrong types and impossible ranges are rejected with the
dotted key that is wrong and what is expected (:class:`ConfigError`)::

    image_size = 256            # pixels, square (or [width, height])
    spp = 8                     # RGB samples per pixel
    model = "ghum"

    [pose]
    source = "model"            # "model" (latent priors), "flow" or "mocap" (ghum_dr.prior)
    scale = 0.15                # model source: angles ~ N(0, (scale * joint range)^2)

    [camera]
    distance = [2.2, 3.6]       # metres from the body centre
    fov_deg = [30.0, 50.0]      # vertical field of view
    azimuth_deg = [-180.0, 180.0]  # around +Y; 0 = in front of the body (+Z)

    [lighting]
    kinds = {environment = 1.0, area = 1.0}   # relative probabilities

    [background]
    kinds = {solid = 1.0, noise = 1.0, images = 0.0}
    folder = ""                 # images for the "images" kind

Ranges are ``[low, high]`` pairs (``low <= high``; equal values fix the quantity) drawn
uniformly. :meth:`SynthConfig.to_dict` gives the fully resolved tree stored in the dataset
manifest (``from_dict(to_dict())`` round-trips).
"""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

POSE_SOURCES = ("model", "flow", "mocap")
LIGHTING_KINDS = ("environment", "area")
BACKGROUND_KINDS = ("solid", "noise", "images")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
MIN_IMAGE_SIZE, MAX_IMAGE_SIZE = 16, 4096

# Linear-RGB diffuse albedos of skin, light to dark (sRGB swatches of the Fitzpatrick/Monk
# scales converted to linear); each sample picks one and jitters it.
SKIN_PALETTE = (
    (0.72, 0.50, 0.40), (0.62, 0.40, 0.30), (0.52, 0.32, 0.22),
    (0.40, 0.23, 0.15), (0.26, 0.14, 0.09), (0.14, 0.07, 0.045),
)


class ConfigError(ValueError):
    """A synth config has an unknown key, a wrong type or an impossible value."""


def _range(low, high):
    return field(default_factory=lambda: [float(low), float(high)])


@dataclass
class ShapeConfig:
    """beta_b ~ N(0, scale^2) per component (the model's latent prior)."""
    scale: float = 1.0


@dataclass
class ExpressionConfig:
    """beta_f ~ N(0, scale^2) per component."""
    scale: float = 0.5


@dataclass
class PoseConfig:
    """Where body poses come from.

    source: ``"model"`` (``GhumModel.sample``: independent Gaussian angles, ``scale`` times
    each joint's range, clipped to the limits), ``"flow"`` (the flow pose prior of
    :mod:`ghum_dr.prior`) or ``"mocap"`` (retargeted motion capture from :mod:`ghum_dr.prior`).
    temperature: flow source only, the prior's sampling temperature.
    """
    source: str = "model"
    scale: float = 0.15
    temperature: float = 0.8


@dataclass
class CameraConfig:
    """A pinhole camera looking at the posed body's bounding-box centre (plus jitter).

    distance: metres from that centre; fov_deg: vertical field of view, degrees;
    azimuth_deg around +Y (0 = in front, the body faces +Z); elevation_deg above the
    horizontal; roll_deg about the viewing axis; target_jitter: standard deviation (metres)
    of a random offset of the look-at point.
    """
    distance: list = _range(2.2, 3.6)
    fov_deg: list = _range(30.0, 50.0)
    azimuth_deg: list = _range(-180.0, 180.0)
    elevation_deg: list = _range(-10.0, 30.0)
    roll_deg: list = _range(-5.0, 5.0)
    target_jitter: float = 0.05


@dataclass
class LightingConfig:
    """Lighting, one kind per sample, drawn with the relative probabilities ``kinds``.

    environment: a procedural sky (gradient from horizon to zenith, a ground colour and a
    sun disc in a random direction) as an ``envmap``, scaled by ``environment_intensity``.
    area: ``area_count`` rectangular area lights (``area_size`` metres wide) at
    ``area_distance`` metres from the body in random directions of the upper hemisphere,
    with radiance ``area_intensity``, plus a dim uniform fill ``area_fill``.
    """
    kinds: dict = field(default_factory=lambda: {"environment": 1.0, "area": 1.0})
    environment_intensity: list = _range(0.9, 1.8)
    sun_elevation_deg: list = _range(15.0, 75.0)
    sun_strength: list = _range(0.0, 8.0)
    area_count: int = 2
    area_size: list = _range(0.5, 1.5)
    area_distance: list = _range(2.0, 4.0)
    area_intensity: list = _range(15.0, 45.0)
    area_fill: float = 0.15


@dataclass
class BackgroundConfig:
    """Background behind the person, one kind per sample (relative probabilities ``kinds``).

    solid: one random colour; noise: smooth random colour noise (``noise_cells`` cells
    across); images: a random crop of an image from ``folder`` (searched recursively for
    PNG/JPEG/BMP/TIFF/WebP files, sorted by path so the choice is reproducible).
    """
    kinds: dict = field(default_factory=lambda: {"solid": 1.0, "noise": 1.0, "images": 0.0})
    folder: str = ""
    noise_cells: list = _range(3, 12)


@dataclass
class SkinConfig:
    """Diffuse skin albedo: one palette entry (linear RGB) per sample, times a brightness
    factor in ``[1 - jitter, 1 + jitter]``."""
    palette: list = field(default_factory=lambda: [list(c) for c in SKIN_PALETTE])
    jitter: float = 0.1


@dataclass
class SynthConfig:
    """Everything a dataset randomises (see the module docstring for the file format)."""
    model: str = "ghum"
    image_size: list = field(default_factory=lambda: [256, 256])
    spp: int = 8
    shape: ShapeConfig = field(default_factory=ShapeConfig)
    expression: ExpressionConfig = field(default_factory=ExpressionConfig)
    pose: PoseConfig = field(default_factory=PoseConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    lighting: LightingConfig = field(default_factory=LightingConfig)
    background: BackgroundConfig = field(default_factory=BackgroundConfig)
    skin: SkinConfig = field(default_factory=SkinConfig)

    @property
    def width(self) -> int:
        return int(self.image_size[0])

    @property
    def height(self) -> int:
        return int(self.image_size[1])

    def to_dict(self) -> dict:
        """The resolved config as plain JSON types (what the manifest stores)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict | None = None, **overrides) -> "SynthConfig":
        """Defaults updated by ``data`` (nested dicts) and then ``overrides`` (top-level
        keys); validated. Raises :class:`ConfigError`."""
        data = dict(data or {})
        data.update(overrides)
        config = _build(cls, data, "")
        validate(config)
        return config

    @classmethod
    def load(cls, path) -> "SynthConfig":
        """Read a ``.toml`` or ``.json`` config file."""
        return cls.from_dict(read_config_file(path))


def read_config_file(path) -> dict:
    """The raw dict of a ``.toml`` / ``.json`` file; :class:`ConfigError` when unreadable."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    text = path.read_text(encoding="utf-8")
    try:
        if path.suffix.lower() == ".toml":
            import tomllib
            return tomllib.loads(text)
        if path.suffix.lower() == ".json":
            data = json.loads(text)
            if not isinstance(data, dict):
                raise ConfigError(f"{path}: the top level must be an object.")
            return data
    except (ValueError, TypeError) as error:  # tomllib/json errors are ValueErrors
        if isinstance(error, ConfigError):
            raise
        raise ConfigError(f"{path}: cannot parse ({error}).") from None
    raise ConfigError(f"{path}: config files are .toml or .json, got {path.suffix!r}.")


# ---------------------------------------------------------------------------- building
def _build(cls, data, prefix):
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix.rstrip('.') or 'config'} must be a table/object, got "
                          f"{type(data).__name__}.")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"unknown config key(s) {', '.join(prefix + k for k in unknown)}; "
                          f"known keys{' of ' + prefix.rstrip('.') if prefix else ''}: "
                          f"{', '.join(fields)}.")
    values = {}
    for name, value in data.items():
        default = getattr(cls(), name)
        key = prefix + name
        if dataclasses.is_dataclass(default):
            values[name] = _build(type(default), value, key + ".")
        else:
            values[name] = _coerce(value, default, key)
    return cls(**values)


def _coerce(value, default, key):
    """Check that ``value`` has the type of ``default`` (ints accepted for floats)."""
    if isinstance(default, bool) or isinstance(default, str):
        if not isinstance(value, type(default)):
            raise ConfigError(f"{key} must be a {type(default).__name__}, got {value!r}.")
        return value
    if isinstance(default, (int, float)):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key} must be a number, got {value!r}.")
        if isinstance(default, int) and int(value) != value:
            raise ConfigError(f"{key} must be an integer, got {value!r}.")
        return type(default)(value)
    if isinstance(default, dict):
        if not isinstance(value, dict):
            raise ConfigError(f"{key} must be a table of name = weight, got {value!r}.")
        return {str(k): _coerce(v, 1.0, f"{key}.{k}") for k, v in value.items()}
    if isinstance(default, list):
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            value = [value]  # e.g. image_size = 256
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key} must be a list, got {value!r}.")
        return [_coerce(v, 1.0, key) if not isinstance(v, (list, tuple)) else
                [_coerce(x, 1.0, key) for x in v] for v in value]
    raise ConfigError(f"{key}: unsupported value {value!r}.")  # pragma: no cover


# ---------------------------------------------------------------------------- validation
def _check_range(key, value, low=-math.inf, high=math.inf, open_low=False):
    if len(value) != 2 or not all(math.isfinite(v) for v in value):
        raise ConfigError(f"{key} must be a [low, high] pair of finite numbers, got {value!r}.")
    a, b = value
    if a > b:
        raise ConfigError(f"{key}: low {a} is above high {b}; expected [low, high].")
    below = a <= low if open_low else a < low
    if below or b > high:
        bounds = f"({low}, {high}]" if open_low else f"[{low}, {high}]"
        raise ConfigError(f"{key} = {value!r} must lie in {bounds}.")


def _check_weights(key, kinds, allowed):
    unknown = sorted(set(kinds) - set(allowed))
    if unknown:
        raise ConfigError(f"{key}: unknown kind(s) {unknown}; expected some of {list(allowed)}.")
    if any(w < 0 or not math.isfinite(w) for w in kinds.values()):
        raise ConfigError(f"{key}: weights must be finite and >= 0, got {kinds}.")
    if not sum(kinds.values()) > 0:
        raise ConfigError(f"{key}: at least one kind needs a positive weight, got {kinds}.")


def _positive(key, value, allow_zero=False):
    if not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        raise ConfigError(f"{key} must be {'>= 0' if allow_zero else '> 0'}, got {value}.")


def validate(c: SynthConfig) -> None:
    """Raise :class:`ConfigError` for impossible values (ranges, sizes, missing folders)."""
    from ghum_dr.model_drjit import available_models

    if c.model not in available_models():
        raise ConfigError(f"model must be one of {available_models()}, got {c.model!r}.")
    if len(c.image_size) == 1:
        c.image_size = [c.image_size[0]] * 2
    if len(c.image_size) != 2 or any(int(s) != s for s in c.image_size):
        raise ConfigError(f"image_size must be an integer or [width, height], got {c.image_size}.")
    c.image_size = [int(s) for s in c.image_size]
    if not all(MIN_IMAGE_SIZE <= s <= MAX_IMAGE_SIZE for s in c.image_size):
        raise ConfigError(f"image_size {c.image_size} must lie in [{MIN_IMAGE_SIZE}, "
                          f"{MAX_IMAGE_SIZE}] pixels.")
    if not 1 <= c.spp <= 1024:
        raise ConfigError(f"spp must lie in [1, 1024], got {c.spp}.")
    _positive("shape.scale", c.shape.scale, allow_zero=True)
    _positive("expression.scale", c.expression.scale, allow_zero=True)
    if c.pose.source not in POSE_SOURCES:
        raise ConfigError(f"pose.source must be one of {list(POSE_SOURCES)}, got {c.pose.source!r}.")
    _positive("pose.scale", c.pose.scale, allow_zero=True)
    _positive("pose.temperature", c.pose.temperature, allow_zero=True)
    cam = c.camera
    _check_range("camera.distance", cam.distance, 0.0, 1e3, open_low=True)
    _check_range("camera.fov_deg", cam.fov_deg, 1.0, 150.0)
    _check_range("camera.azimuth_deg", cam.azimuth_deg, -360.0, 360.0)
    _check_range("camera.elevation_deg", cam.elevation_deg, -89.0, 89.0)
    _check_range("camera.roll_deg", cam.roll_deg, -180.0, 180.0)
    _positive("camera.target_jitter", cam.target_jitter, allow_zero=True)
    light = c.lighting
    _check_weights("lighting.kinds", light.kinds, LIGHTING_KINDS)
    _check_range("lighting.environment_intensity", light.environment_intensity, 0.0)
    _check_range("lighting.sun_elevation_deg", light.sun_elevation_deg, -90.0, 90.0)
    _check_range("lighting.sun_strength", light.sun_strength, 0.0)
    if not 1 <= light.area_count <= 8:
        raise ConfigError(f"lighting.area_count must lie in [1, 8], got {light.area_count}.")
    _check_range("lighting.area_size", light.area_size, 0.0, 100.0, open_low=True)
    _check_range("lighting.area_distance", light.area_distance, 0.0, 1e3, open_low=True)
    _check_range("lighting.area_intensity", light.area_intensity, 0.0)
    _positive("lighting.area_fill", light.area_fill, allow_zero=True)
    bg = c.background
    _check_weights("background.kinds", bg.kinds, BACKGROUND_KINDS)
    _check_range("background.noise_cells", bg.noise_cells, 1.0, 256.0)
    if bg.kinds.get("images", 0.0) > 0:
        if not bg.folder:
            raise ConfigError("background.kinds.images > 0 needs background.folder (a folder "
                              "of background images).")
        if not background_images(bg.folder):
            raise ConfigError(f"background.folder {bg.folder!r} holds no images "
                              f"({', '.join(IMAGE_SUFFIXES)}).")
    skin = c.skin
    if not skin.palette or any(len(p) != 3 or not all(0.0 <= x <= 1.0 for x in p)
                               for p in skin.palette):
        raise ConfigError(f"skin.palette must be a non-empty list of [r, g, b] linear albedos "
                          f"in [0, 1], got {skin.palette}.")
    if not 0.0 <= skin.jitter < 1.0:
        raise ConfigError(f"skin.jitter must lie in [0, 1), got {skin.jitter}.")


def background_images(folder) -> list[Path]:
    """Image files under ``folder`` (recursive), sorted; [] for a missing folder."""
    root = Path(folder).expanduser()
    if not root.is_dir():
        return []
    return sorted(p for p in root.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
