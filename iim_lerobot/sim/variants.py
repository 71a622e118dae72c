"""The bag variants: one table of data. Sizes lie inside the paper's range (33.7-42.5 cm wide,
40.2-42.3 cm long laid flat, handles included). ``white``, ``red`` and ``black`` are the demonstrated
kinds, ``grey`` is held out. Any other bag is a ``BagParams`` passed through the env config.
"""

from __future__ import annotations

import ast
import json
from dataclasses import asdict, dataclass, field, fields, replace


@dataclass(frozen=True)
class Filler:
    """A rigid object in the bottom of the bag: ``box`` (half sizes) or ``bottle`` (radius, half height).

    A box's edges and corners are rounded with ``edge_radius`` (m): it is the box shrunk by that radius,
    swept by a sphere of it. Why: a sharp-edged box pokes out through the film. The film's bottom row of
    triangles is 4 cm tall and cannot wrap a 5-6 cm deep box edge, so the edge slid past the bottom seam.
    At the expert's end states a sharp box stands 15-70 mm out on every red start, 28-43 mm with white's
    box, 24-31 mm with black's. With 1.5 cm edges it stays within the film's few millimetres. Bottles
    do not poke out. The paper's fillers (cloths, paperboards, bottles, tape rolls, batteries) have no sharp
    5 cm edges either."""

    kind: str = "box"
    size: tuple[float, ...] = (0.07, 0.025, 0.06)
    mass: float = 0.3
    edge_radius: float = 0.015


@dataclass(frozen=True)
class BagParams:
    width: float = 0.38  # m, laid flat
    length: float = 0.41  # m, bottom seam to handle top, laid flat
    handle_length: float = 0.14  # m, from the mouth to the handle top
    handle_width: float = 0.08  # m, each handle column, from the side fold to the mouth cut, laid flat
    # m, the side gussets' full depth: the bag opened is width x gusset_depth; laid flat, each gusset is
    # folded in by half of it. A handle's loop opens about as wide as this. 0 is the flat "pillow" bag with
    # no gusset, the reference the benchmarks measure against (its handles open only as slits).
    gusset_depth: float = 0.12
    young: float = 2e8  # Pa; with the thickness this sets stretch (E t) and bending (E t^3 / 12) stiffness
    thickness: float = 1.5e-4  # m
    yield_strain: tuple[float, float] = (0.02, 0.02)  # stretching, bending yield strain: creases stay
    mass: float = 0.02  # kg, film only
    friction: float = 0.6
    rgba: tuple[float, float, float, float] = (0.95, 0.95, 0.95, 0.8)  # translucent
    pattern_rgb: tuple[float, float, float] = (0.6, 0.6, 0.65)  # the printed pattern SfM matches on
    fillers: tuple[Filler, ...] = field(default_factory=lambda: (Filler(),))

    def validate(self) -> BagParams:
        limits = {
            "width": (0.25, 0.55),
            "length": (0.30, 0.55),
            "handle_length": (0.06, 0.22),
            "young": (1e6, 1e10),
            "thickness": (1e-5, 5e-4),
            "mass": (0.002, 0.2),
            "friction": (0.05, 2.0),
        }
        for name, (lo, hi) in limits.items():
            v = getattr(self, name)
            if not lo <= v <= hi:
                raise ValueError(f"bag parameter {name}={v} is outside [{lo}, {hi}]")
        if not 0.03 <= self.handle_width <= 0.3 * self.width:
            raise ValueError(f"bag parameter handle_width={self.handle_width} must lie in [0.03, 0.3*width]")
        if self.gusset_depth != 0.0 and not 0.04 <= self.gusset_depth <= 0.5 * self.width:
            raise ValueError(
                f"bag parameter gusset_depth={self.gusset_depth} must be 0 (a flat bag) or lie in "
                f"[0.04, 0.5*width={0.5 * self.width:.3f}]"
            )
        if self.gusset_depth / 2 > self.handle_width - 0.01:
            raise ValueError(
                f"bag parameter gusset_depth={self.gusset_depth}: half of it (the gusset folded in) must "
                f"stay at least 1 cm inside handle_width={self.handle_width}, or the mouth cut opens it"
            )
        if self.handle_length > 0.6 * self.length:
            raise ValueError(f"bag parameter handle_length={self.handle_length} exceeds 0.6*length")
        if not 0.0 < self.rgba[3] <= 1.0:
            raise ValueError(f"bag parameter rgba alpha={self.rgba[3]} must lie in (0, 1]")
        if not self.fillers:
            raise ValueError("bag parameter fillers is empty: a bag needs a filler to stand")
        for f in self.fillers:
            if f.kind not in ("box", "bottle"):
                raise ValueError(f"filler kind={f.kind!r} must be 'box' or 'bottle'")
            if not 0.01 <= f.mass <= 2.0:
                raise ValueError(f"filler mass={f.mass} is outside [0.01, 2.0] kg")
            if f.kind == "box" and not 0.0 <= f.edge_radius < min(f.size[:3]):
                raise ValueError(
                    f"filler edge_radius={f.edge_radius} must lie in [0, {min(f.size[:3])}), "
                    "below the box's smallest half size"
                )
        return self

    @property
    def body_length(self) -> float:
        return self.length - self.handle_length

    def to_dict(self) -> dict:
        return asdict(self)


_BOX = Filler("box", (0.07, 0.025, 0.06), 0.3)
_BOTTLE = Filler("bottle", (0.035, 0.07), 0.35)
_FLAT_BOX = Filler("box", (0.08, 0.03, 0.04), 0.4)

VARIANTS: dict[str, BagParams] = {
    "white": BagParams(width=0.38, length=0.41, handle_length=0.14, gusset_depth=0.12,
                       rgba=(0.95, 0.95, 0.95, 0.8), pattern_rgb=(0.55, 0.6, 0.7), fillers=(_BOX, _BOTTLE)),
    "red": BagParams(width=0.35, length=0.402, handle_length=0.13, gusset_depth=0.11,
                     rgba=(0.85, 0.12, 0.1, 0.8), pattern_rgb=(0.95, 0.8, 0.3), mass=0.018,
                     fillers=(_BOX, _FLAT_BOX)),
    "black": BagParams(width=0.42, length=0.423, handle_length=0.15, handle_width=0.09, gusset_depth=0.14,
                       rgba=(0.12, 0.12, 0.12, 0.85), pattern_rgb=(0.7, 0.7, 0.7), mass=0.024,
                       fillers=(_BOTTLE, _FLAT_BOX)),
    "grey": BagParams(width=0.40, length=0.415, handle_length=0.14, handle_width=0.085, gusset_depth=0.13,
                      rgba=(0.55, 0.56, 0.58, 0.8), pattern_rgb=(0.2, 0.25, 0.3), mass=0.022, young=1.6e8,
                      fillers=(_BOX, _BOTTLE, _FLAT_BOX)),
}  # fmt: skip
DEMONSTRATED = ("white", "red", "black")
HELD_OUT = ("grey",)


_FLOAT_FIELDS = (
    "width",
    "length",
    "handle_length",
    "handle_width",
    "gusset_depth",
    "young",
    "thickness",
    "mass",
    "friction",
)
_TUPLE_FIELDS = {"yield_strain": 2, "rgba": 4, "pattern_rgb": 3}


def _number(name: str, value: object) -> float:
    """A bag parameter as a float: numbers, and numeric strings (``"1.2e8"``: a command line's YAML reader
    keeps an exponent without a dot as a string)."""
    if value is None:
        raise ValueError(f"bag parameter {name} has no value")
    if isinstance(value, bool):
        raise ValueError(f"bag parameter {name}={value!r} is not a number")
    if isinstance(value, int | float):
        return float(value)
    if isinstance(value, str):
        try:
            return float(value.strip())
        except ValueError:
            pass
    raise ValueError(f"bag parameter {name}={value!r} is not a number")


def _numbers(name: str, value: object, n: int | None = None) -> tuple[float, ...]:
    if value is None:
        raise ValueError(f"bag parameter {name} has no value")
    if not isinstance(value, list | tuple):
        raise ValueError(f"bag parameter {name}={value!r} must be a list of numbers")
    if n is not None and len(value) != n:
        raise ValueError(f"bag parameter {name}={list(value)!r} must hold {n} numbers, not {len(value)}")
    return tuple(_number(f"{name}[{i}]", v) for i, v in enumerate(value))


def _filler(i: int, f: object) -> Filler:
    if isinstance(f, Filler):
        return f
    if not isinstance(f, dict):
        raise ValueError(f'bag parameter fillers[{i}]={f!r} must be an object such as {{"kind": "box"}}')
    known = {x.name for x in fields(Filler)}
    unknown = sorted(set(f) - known)
    if unknown:
        raise ValueError(f"unknown filler parameters {unknown} in fillers[{i}]; known: {sorted(known)}")
    over: dict = dict(f)
    if "kind" in over and over["kind"] is None:
        raise ValueError(f"bag parameter fillers[{i}].kind has no value")
    for k in ("mass", "edge_radius"):
        if k in over:
            over[k] = _number(f"fillers[{i}].{k}", over[k])
    if "size" in over:
        over["size"] = _numbers(f"fillers[{i}].size", over["size"])
    return Filler(**over)


def bag_from_text(text: str) -> str | dict:
    """What a person types for a bag: a variant name stays a string, a JSON object (``'{"variant": "red",
    "width": 0.4}'``) becomes a dict of overrides. A Python dict literal is taken too: the lerobot command
    line (draccus reads each value as YAML) hands a JSON value over as the ``str()`` of a dict."""
    stripped = str(text).strip()
    if not stripped.startswith("{"):
        return stripped
    try:
        value = json.loads(stripped)
    except json.JSONDecodeError as e:
        try:
            value = ast.literal_eval(stripped)
        except (ValueError, SyntaxError):
            raise ValueError(f"bag {text!r} looks like JSON but does not parse: {e}") from e
    if not isinstance(value, dict):
        raise ValueError(f"bag {text!r} must be a variant name or a JSON object")
    return value


def bag_label(bag: str | dict) -> str:
    """A short name of a bag for tables: the variant name, or the JSON of the overrides."""
    return bag if isinstance(bag, str) else json.dumps(bag, separators=(",", ":"))


def resolve_bag(bag: str | BagParams | dict) -> BagParams:
    """A variant name, a ``BagParams`` or a dict of overrides (``{"variant": "red", "width": 0.4}``).

    Numbers may be given as numeric strings; a parameter given without a value (None) is refused by name."""
    if isinstance(bag, BagParams):
        return bag.validate()
    if isinstance(bag, str):
        if bag not in VARIANTS:
            raise ValueError(f"unknown bag variant {bag!r}; known: {sorted(VARIANTS)}")
        return VARIANTS[bag]
    if isinstance(bag, dict):
        over = dict(bag)
        variant = over.pop("variant", "white")
        if variant is None:
            raise ValueError("bag parameter variant has no value")
        base = resolve_bag(str(variant))
        known = {f.name for f in fields(BagParams)}
        unknown = sorted(set(over) - known)
        if unknown:
            raise ValueError(f"unknown bag parameters {unknown}; known: {sorted(known)}")
        for k in _FLOAT_FIELDS:
            if k in over:
                over[k] = _number(k, over[k])
        for k, n in _TUPLE_FIELDS.items():
            if k in over:
                over[k] = _numbers(k, over[k], n)
        if "fillers" in over:
            if over["fillers"] is None:
                raise ValueError("bag parameter fillers has no value")
            if not isinstance(over["fillers"], list | tuple):
                raise ValueError(f"bag parameter fillers={over['fillers']!r} must be a list of objects")
            over["fillers"] = tuple(_filler(i, f) for i, f in enumerate(over["fillers"]))
        return replace(base, **over).validate()
    raise TypeError(f"bag must be a variant name, BagParams or dict, got {type(bag).__name__}")
