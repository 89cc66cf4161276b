"""Scenario files: the table, the objects on it and the boxes to release into.

A scenario is a TOML file under ``configs/scenarios/``::

    [table]
    size_mm = [1200, 900]
    friction = 0.6

    [[boxes]]
    name = "fruit"
    position_mm = [150, 200]
    size_mm = [160, 160, 60]

    [[objects]]
    name = "cube"
    shape = "box"
    size_mm = [50, 50, 50]
    position_mm = [0, 0]
    mass_kg = 0.15
    friction = 0.9
    box = "fruit"

Positions are in the table frame (mm, origin at the table centre on its
surface, z up); an object is set down so that its lowest point touches the
table unless ``position_mm`` gives a z.  Every error names the file, the
entry and the field.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from telegrasp.shared.config import default_config_dir

#: The scenario files shipped with the project (``$TELEGRASP_CONFIG_DIR/scenarios`` if set).
SCENARIO_DIR = default_config_dir() / "scenarios"

#: How many numbers ``size_mm`` takes per shape, and what they mean.
SHAPE_SIZES: dict[str, tuple[int, str]] = {
    "box": (3, "x, y, z edge lengths"),
    "cylinder": (2, "radius, height"),
    "sphere": (1, "radius"),
    "mug": (2, "outer radius, height (a handle is added on +x)"),
    "cup": (3, "top radius, bottom radius, height (a tapered paper cup)"),
    "urdf": (0, "none: the URDF sets the size; use scale"),
}


class ScenarioError(ValueError):
    """A scenario file that cannot be used; the message names the field."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class TableSpec(_Model):
    """The table: a slab whose top surface is the table frame's z = 0."""

    size_mm: tuple[float, float] = Field((1200.0, 900.0), description="Top x, y extent, mm.")
    thickness_mm: float = Field(40.0, gt=0, description="Slab thickness, mm.")
    friction: float = Field(0.6, ge=0, le=5, description="Lateral friction coefficient.")
    rgba: tuple[float, float, float, float] = Field(
        (0.62, 0.5, 0.38, 1.0), description="Colour, 0..1 each."
    )


class BoxSpec(_Model):
    """An open-topped box on the table that objects are released into."""

    name: str = Field(min_length=1, description="Box name objects refer to.")
    position_mm: tuple[float, float] = Field(description="Centre x, y on the table, mm.")
    size_mm: tuple[float, float, float] = Field(
        (160.0, 160.0, 60.0), description="Outer x, y extent and wall height, mm."
    )
    wall_mm: float = Field(6.0, gt=0, description="Wall thickness, mm.")
    rgba: tuple[float, float, float, float] = Field(
        (0.85, 0.8, 0.3, 1.0), description="Colour, 0..1 each."
    )


class ObjectSpec(_Model):
    """One object on the table."""

    name: str = Field(min_length=1, description="Unique object name.")
    shape: Literal["box", "cylinder", "sphere", "mug", "cup", "urdf"] = Field(
        description="Geometry kind; see SHAPE_SIZES for what size_mm means."
    )
    size_mm: tuple[float, ...] = Field((), description="Shape dimensions, mm.")
    urdf: str | None = Field(
        None, description="URDF file for shape 'urdf': relative to pybullet_data or absolute."
    )
    scale: float = Field(1.0, gt=0, description="URDF global scaling factor.")
    position_mm: tuple[float, ...] = Field(
        description="x, y (set down on the table) or x, y, z of the centre, mm."
    )
    rpy_deg: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="Orientation as roll, pitch, yaw, degrees."
    )
    mass_kg: float = Field(gt=0, le=20, description="Mass, kg.")
    friction: float = Field(0.9, ge=0, le=5, description="Lateral friction coefficient.")
    strength_n: float | None = Field(
        None, gt=0,
        description="Summed grip normal force the object withstands before it is "
        "crushed, N; absent = does not break.",
    )
    box: str | None = Field(None, description="Name of the box this object belongs in.")
    grasp_height_mm: float = Field(
        50.0, gt=0,
        description="Grasp-centre height an operator descends to for this object, mm "
        "(the paper's three 5 cm descents from 20 cm give 50).",
    )
    rgba: tuple[float, float, float, float] = Field(
        (0.8, 0.2, 0.2, 1.0), description="Colour, 0..1 each."
    )

    @model_validator(mode="after")
    def _check_shape(self) -> ObjectSpec:
        need, meaning = SHAPE_SIZES[self.shape]
        if len(self.size_mm) != need:
            raise ValueError(
                f"size_mm for shape {self.shape!r} needs {need} numbers ({meaning}), "
                f"got {list(self.size_mm)}"
            )
        if any(v <= 0 for v in self.size_mm):
            raise ValueError(f"size_mm values must be positive, got {list(self.size_mm)}")
        if self.shape == "urdf" and not self.urdf:
            raise ValueError("shape 'urdf' needs a urdf = \"path\" field")
        if self.shape != "urdf" and self.urdf:
            raise ValueError(f"urdf is only used with shape 'urdf', not {self.shape!r}")
        if len(self.position_mm) not in (2, 3):
            raise ValueError(f"position_mm needs x, y or x, y, z, got {list(self.position_mm)}")
        if self.shape == "cup" and self.size_mm[1] > self.size_mm[0]:
            raise ValueError("a cup's bottom radius must not exceed its top radius")
        return self


class Scenario(_Model):
    """A whole scene."""

    table: TableSpec = Field(default_factory=TableSpec, description="The table.")
    boxes: tuple[BoxSpec, ...] = Field((), description="Boxes to release into.")
    objects: tuple[ObjectSpec, ...] = Field((), description="Objects on the table.")

    @model_validator(mode="after")
    def _check_names(self) -> Scenario:
        names = [o.name for o in self.objects]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"object names must be unique; repeated: {sorted(dup)}")
        boxes = {b.name for b in self.boxes}
        if len(boxes) != len(self.boxes):
            raise ValueError("box names must be unique")
        for i, o in enumerate(self.objects):
            if o.box is not None and o.box not in boxes:
                raise ValueError(
                    f"objects[{i}] ({o.name}): box {o.box!r} is not one of {sorted(boxes)}"
                )
        return self

    def object(self, name: str) -> ObjectSpec:
        """The object called ``name``; ``KeyError`` naming the known ones otherwise."""
        for o in self.objects:
            if o.name == name:
                return o
        raise KeyError(f"no object {name!r}; known: {[o.name for o in self.objects]}")

    def only(self, name: str, position_mm: tuple[float, ...] | None = None) -> Scenario:
        """This scene with just object ``name`` (optionally moved) and no boxes."""
        obj = self.object(name)
        if position_mm is not None:
            obj = obj.model_copy(update={"position_mm": tuple(position_mm)})
        return self.model_copy(update={"objects": (obj,), "boxes": ()})


def parse_scenario(data: dict, source: str = "<scenario>") -> Scenario:
    """Validate a scenario mapping.

    Raises
    ------
    ScenarioError
        Naming ``source``, the entry (``objects[2] (mug)``) and the field.
    """
    try:
        return Scenario.model_validate(data)
    except ValidationError as exc:
        lines = []
        for err in exc.errors():
            loc = list(err["loc"])
            where: list[str] = []
            for i, part in enumerate(loc):
                if isinstance(part, int) and i > 0:
                    entry = data.get(str(loc[i - 1]), [])
                    label = ""
                    if isinstance(entry, list) and part < len(entry) and isinstance(
                        entry[part], dict
                    ) and "name" in entry[part]:
                        label = f" ({entry[part]['name']})"
                    where[-1] = f"{where[-1]}[{part}]{label}"
                else:
                    where.append(str(part))
            field = ".".join(where) or "(top level)"
            value = err.get("input")
            shown = "" if isinstance(value, dict) else f" (got {value!r})"
            lines.append(f"  {field}: {err['msg']}{shown}")
        raise ScenarioError(f"invalid scenario {source}:\n" + "\n".join(lines)) from None


def load_scenario(path: Path | str) -> Scenario:
    """Read and validate a scenario TOML file (see :func:`parse_scenario`)."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read: {exc.strerror}") from None
    return parse_scenario(data, str(path))
