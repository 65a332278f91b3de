"""Depth profiles and their HDF5 file format (schema: ``docs/data-format.md``).

One container for every depth-resolved result of the project: coarse-grained DEM profiles
(``dem_reference.coarse_graining``, one :class:`ProfileSet` per coarse-graining width w) and
continuum solutions (``solver``, one set, ``width=None``). Calibration reads both through
:meth:`Profiles.read`.

Layout of a file::

    /                       root attributes: schema, schema_version, source, package_version,
                            created, plus free provenance (seed, theta, N, box, ...)
    /<set name>/            one group per width, e.g. "w_0.05", "w_1", or "continuum";
                            attribute ``width`` (absent for a continuum profile)
    /<set name>/<field>     dataset, first axis along z; attributes ``units``, ``description``
    /<set name>/component, row, column
                            labels "x", "y", "z" of the vector and tensor axes

``z``, ``component``, ``row`` and ``column`` are HDF5 dimension scales attached to every
field, so that xarray (``engine="h5netcdf"``) opens a group as a Dataset with named
dimensions (other trailing axes get scales ``<field>_axis<k>``). Every dataset carries an
HDF5 Fletcher-32 checksum, and the root attribute ``content_sha256`` is a SHA-256 digest of
all stored values and attributes, so corrupted bytes fail the read.

Units are the paper's dimensionless units d = m = g = 1 (Sec. II); the ``units`` attribute
spells them with three unit names that pint parses once they are defined
(:data:`PINT_DEFINITIONS`): ``particle_diameter``, ``particle_mass``,
``gravity_acceleration``.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import re
from dataclasses import dataclass
from typing import Any, Iterable, Mapping

import numpy as np

from .atomic import atomic_path

__all__ = [
    "FieldSpec",
    "FIELD_SPECS",
    "PINT_DEFINITIONS",
    "DIMENSION_LABELS",
    "REQUIRED_FIELDS",
    "SCHEMA_NAME",
    "SCHEMA_VERSION",
    "ProfileSet",
    "Profiles",
    "ProfilesFormatError",
    "width_group_name",
]

SCHEMA_NAME = "granular-chute-profiles"
#: 2: dimension scales, pint-parsable units, checksums; files of version 1 stay readable.
SCHEMA_VERSION = 2
_READABLE_VERSIONS = (1, 2)

#: pint definitions of the units of the ``units`` attributes: each a base unit of a
#: dimension of its own, as the simulation is dimensionless until the user chooses d, m and
#: g (then e.g. ``ureg.define("particle_diameter = 2 mm")`` instead).
PINT_DEFINITIONS = (
    "particle_diameter = [dem_length]",
    "particle_mass = [dem_mass]",
    "gravity_acceleration = [dem_acceleration]",
)
# units in the paper's dimensionless system (d = m = g = 1), spelled as pint expressions
_LENGTH = "particle_diameter"
_DENSITY = "particle_mass / particle_diameter ** 3"
_VELOCITY = "(gravity_acceleration * particle_diameter) ** 0.5"
_STRESS = "particle_mass * gravity_acceleration / particle_diameter ** 2"
_RATE = "(gravity_acceleration / particle_diameter) ** 0.5"
_NONE = "dimensionless"
_TEMPERATURE = "gravity_acceleration * particle_diameter"

#: Dimension-scale datasets of each group besides ``z``: the axes of vectors (``component``)
#: and tensors (``row``, ``column``), labelled x, y, z.
DIMENSION_LABELS = ("component", "row", "column")
_AXIS_LABELS = ("x", "y", "z")
_AXIS_SCALE = re.compile(r".+_axis[0-9]+")  # dimension scales of other trailing axes
#: Root attribute holding the SHA-256 digest of the stored content (``_content_digest``).
DIGEST_ATTRIBUTE = "content_sha256"
# attributes HDF5 keeps for dimension scales (object references: not content)
_SCALE_ATTRIBUTES = ("CLASS", "NAME", "REFERENCE_LIST", "DIMENSION_LIST", "_Netcdf4Dimid",
                     "_Netcdf4Coordinates")


class ProfilesFormatError(ValueError):
    """A profiles file, group or field is missing, malformed or inconsistent.

    A ``ValueError`` so that the ``chute`` command line reports it as one clear line. A file
    that does not exist raises ``FileNotFoundError`` instead.
    """


@dataclass(frozen=True)
class FieldSpec:
    """Shape, units and meaning of a known profile field.

    Attributes
    ----------
    trailing_shape : tuple of int
        Shape after the leading z axis: ``()`` scalar, ``(3,)`` vector, ``(3, 3)`` tensor.
    units : str
        Units: a pint expression in ``particle_diameter``, ``particle_mass``,
        ``gravity_acceleration`` (:data:`PINT_DEFINITIONS`), ``dimensionless`` or ``radian``.
    description : str
        Meaning and the paper's equation.
    """

    trailing_shape: tuple[int, ...]
    units: str
    description: str


def _descriptor_specs() -> dict[str, FieldSpec]:
    specs = {}
    tensors = {
        "stress": ("total stress", _STRESS),
        "contact_stress": ("contact stress", _STRESS),
        "kinetic_stress": ("kinetic stress", _STRESS),
        "fabric": ("fabric", _NONE),
    }
    for prefix, (label, units) in tensors.items():
        specs[f"{prefix}_pressure"] = FieldSpec((), units, f"tr/3 of the {label} (Eq 10b)")
        specs[f"{prefix}_deviatoric_ratio"] = FieldSpec(
            (), _NONE, f"s_D* of the symmetric part of the {label} (Eq 30a)")
        specs[f"{prefix}_eigenvalue_ratio"] = FieldSpec(
            (), _NONE, f"Lambda_12 = lambda2/lambda1 of the {label} deviator (Eq 30b)")
        specs[f"{prefix}_orientation"] = FieldSpec(
            (), "radian",
            f"orientation phi of the major principal direction of the {label} (Eq 24)")
        specs[f"{prefix}_lag_angle"] = FieldSpec(
            (), "radian",
            f"Delta phi = phi - pi/4 of the {label}, relative to simple shear (Eq 31)")
    return specs


#: Known fields. Unknown fields may be stored too (first axis along z; units from the writer).
FIELD_SPECS: dict[str, FieldSpec] = {
    "z": FieldSpec((), _LENGTH, "height of the grid points, strictly increasing"),
    "density": FieldSpec((), _DENSITY, "mass density rho (Eq 4)"),
    "volume_fraction": FieldSpec((), _NONE, "volume fraction nu = rho/rho_p (Eq 6)"),
    "momentum_density": FieldSpec((3,), f"{_DENSITY} * {_VELOCITY}", "momentum density j (Eq 7)"),
    "velocity": FieldSpec((3,), _VELOCITY, "velocity V = j/rho (Eq 8)"),
    "stress": FieldSpec((3, 3), _STRESS,
                        "total stress, compressive positive; DEM: contact + reduced kinetic "
                        "stress (Eqs 10a, 34)"),
    "contact_stress": FieldSpec((3, 3), _STRESS,
                                "contact stress sigma^c, flow-flow plus flow-base (Eqs 10d-e); "
                                "[a, b] = sum f_a r_b"),
    "base_contact_stress": FieldSpec((3, 3), _STRESS, "flow-base part of sigma^c (Eq 10e)"),
    "kinetic_stress": FieldSpec((3, 3), _STRESS, "kinetic stress sigma^k (Eqs 10c, 11)"),
    "reduced_kinetic_stress": FieldSpec((3, 3), _STRESS,
                                        "kinetic stress with xx reduced by rho gamma_dot^2 w^2/3 "
                                        "(Eq 34)"),
    "kinetic_stress_star": FieldSpec((3, 3), _STRESS,
                                     "kinetic stress with v* = v_i - V(z_i) against a reference "
                                     "velocity profile at the particle positions (Eq 33)"),
    "momentum_flux": FieldSpec((3, 3), _STRESS, "sum m v v W, time averaged (Eq 10c before "
                                                "subtracting rho V V)"),
    "pressure": FieldSpec((), _STRESS, "pressure p = tr(stress)/3 (Eq 10b)"),
    "traction": FieldSpec((3,), f"{_STRESS} / {_LENGTH}",
                          "boundary interaction force density t (Eq 12)"),
    "granular_temperature": FieldSpec((), _TEMPERATURE, "T_g = tr(sigma^k)/(3 rho) (Eq 14)"),
    "reduced_granular_temperature": FieldSpec(
        (), _TEMPERATURE, "T'_g = (sigma^k'_xx + sigma^k_yy + sigma^k_zz)/(3 rho) (Sec. V A)"),
    "kinetic_temperature": FieldSpec((), f"particle_mass * {_TEMPERATURE}",
                                     "T_B = tr(sigma^k)/(3 n), n = rho/m (Sec. III C)"),
    "fabric": FieldSpec((3, 3), _NONE, "fabric tensor F (Eq 15)"),
    "coordination_number": FieldSpec((), _NONE, "Z = tr(F)/nu (Eq 16)"),
    "shear_rate": FieldSpec((), _RATE, "gamma_dot = dV_x/dz; DEM: centred differences (Eq 38)"),
    "shear_rate_analytic": FieldSpec(
        (), _RATE,
        "dV_x/dz from the kernel's analytic derivative, (rho dj_x/dz - j_x drho/dz)/rho^2"),
    "density_gradient": FieldSpec((), f"{_DENSITY} / {_LENGTH}",
                                  "d rho/dz from the kernel derivative"),
    "momentum_density_gradient": FieldSpec((3,), f"{_DENSITY} / {_LENGTH} * {_VELOCITY}",
                                           "dj/dz from the kernel derivative"),
    "inertial_number": FieldSpec((), _NONE, "I = gamma_dot d sqrt(rho_p/p) (Eq 1)"),
    **_descriptor_specs(),
}

#: Fields every profile set must contain (DEM and continuum alike).
REQUIRED_FIELDS: tuple[str, ...] = (
    "z", "volume_fraction", "velocity", "stress", "shear_rate", "inertial_number",
)


def width_group_name(width: float | None) -> str:
    """Group name for a coarse-graining width: ``w_0.05``, ``w_1``; ``continuum`` for None."""
    if width is None:
        return "continuum"
    return f"w_{float(width):g}"


def _check_field(set_name: str, name: str, values: np.ndarray, n: int | None) -> None:
    if values.ndim == 0:
        raise ProfilesFormatError(f"profile set {set_name!r}: field {name!r} is a scalar; "
                                  "fields need a leading z axis")
    if n is not None and values.shape[0] != n:
        raise ProfilesFormatError(
            f"profile set {set_name!r}: field {name!r} has {values.shape[0]} points along z, "
            f"expected {n} (the length of 'z')")
    spec = FIELD_SPECS.get(name)
    if spec is not None and values.shape[1:] != spec.trailing_shape:
        expected = ("n",) + spec.trailing_shape
        raise ProfilesFormatError(
            f"profile set {set_name!r}: field {name!r} has shape {values.shape}, expected "
            f"{expected}")


@dataclass(frozen=True, eq=False)
class ProfileSet:
    """Depth profiles on one z grid, for one coarse-graining width (or a continuum solution).

    Parameters
    ----------
    fields : mapping of str to array_like
        Field name -> array with leading axis along z, shape ``(n,)``, ``(n, 3)`` or
        ``(n, 3, 3)`` (see :data:`FIELD_SPECS`). Must contain every name in
        :data:`REQUIRED_FIELDS`; ``z`` strictly increasing. NaN marks undefined values
        (e.g. velocity where the density vanishes).
    width : float or None
        Coarse-graining width w (> 0); None for a continuum (solver) profile.
    name : str, optional
        Group name; default :func:`width_group_name` of ``width``.
    units : mapping of str to str, optional
        Units of fields not in :data:`FIELD_SPECS` (known fields use the registry).
    """

    fields: Mapping[str, Any]
    width: float | None = None
    name: str = ""
    units: Mapping[str, str] | None = None

    def __post_init__(self):
        name = self.name or width_group_name(self.width)
        if "/" in name or not name.strip():
            raise ProfilesFormatError(f"profile set name {name!r} must be non-empty without '/'")
        object.__setattr__(self, "name", name)
        if self.width is not None:
            width = float(self.width)
            if not (np.isfinite(width) and width > 0):
                raise ProfilesFormatError(f"profile set {name!r}: width must be a positive "
                                          f"finite number or None, got {self.width!r}")
            object.__setattr__(self, "width", width)
        missing = [f for f in REQUIRED_FIELDS if f not in self.fields]
        if missing:
            raise ProfilesFormatError(
                f"profile set {name!r}: missing required field(s) {missing}; required are "
                f"{list(REQUIRED_FIELDS)}")
        arrays = {}
        for key, value in self.fields.items():
            if not isinstance(key, str) or not key or "/" in key:
                raise ProfilesFormatError(f"profile set {name!r}: invalid field name {key!r}")
            if key in DIMENSION_LABELS or _AXIS_SCALE.fullmatch(key):
                raise ProfilesFormatError(f"profile set {name!r}: {key!r} is reserved for the "
                                          "labels of the vector and tensor axes")
            try:
                array = np.array(value, dtype=float)
            except (TypeError, ValueError) as exc:
                raise ProfilesFormatError(
                    f"profile set {name!r}: field {key!r} is not numeric ({exc})") from None
            array.setflags(write=False)
            arrays[key] = array
        z = arrays["z"]
        if z.ndim != 1 or z.size < 1:
            raise ProfilesFormatError(f"profile set {name!r}: 'z' must be 1-D and non-empty, "
                                      f"got shape {z.shape}")
        if not np.isfinite(z).all() or np.any(np.diff(z) <= 0):
            raise ProfilesFormatError(f"profile set {name!r}: 'z' must be finite and strictly "
                                      "increasing")
        for key, array in arrays.items():
            _check_field(name, key, array, z.size)
        object.__setattr__(self, "fields", arrays)
        object.__setattr__(self, "units", dict(self.units or {}))

    @property
    def z(self) -> np.ndarray:
        """Grid heights, shape (n,)."""
        return self.fields["z"]

    def __getitem__(self, field: str) -> np.ndarray:
        try:
            return self.fields[field]
        except KeyError:
            raise KeyError(f"profile set {self.name!r} has no field {field!r}; available: "
                           f"{sorted(self.fields)}") from None

    def __contains__(self, field: object) -> bool:
        return field in self.fields

    def keys(self) -> list[str]:
        """Field names, sorted."""
        return sorted(self.fields)

    def units_of(self, field: str) -> str:
        """Units of a field (registry first, then the set's own ``units``; '' if unknown)."""
        if field in FIELD_SPECS:
            return FIELD_SPECS[field].units
        return self.units.get(field, "")

    def to_xarray(self, attrs: Mapping[str, Any] | None = None):
        """The set as an ``xarray.Dataset`` (needs the optional dependency xarray).

        Dimensions ``z`` (coordinate), ``component`` (vectors), ``row`` and ``column``
        (tensors: row = force component a, column = branch component b), labelled x, y, z;
        every variable has the attributes ``units`` (:data:`PINT_DEFINITIONS`) and
        ``description``; ``attrs`` become the Dataset's attributes (with ``width``).

        Raises
        ------
        ImportError
            xarray is not installed.
        """
        try:
            import xarray as xr
        except ImportError:
            raise ImportError("Profiles.to_xarray needs xarray: pip install xarray (or "
                              "granular-chute[xarray])") from None
        variables = {}
        for key, values in self.fields.items():
            if key == "z":
                continue
            dims = ("z",) + _trailing_dims(key, values.shape[1:])
            spec = FIELD_SPECS.get(key)
            variables[key] = (dims, np.asarray(values), {
                "units": self.units_of(key), "description": spec.description if spec else ""})
        coords = {"z": ("z", np.asarray(self.z), {"units": _LENGTH,
                                                  "description": FIELD_SPECS["z"].description})}
        for label in DIMENSION_LABELS:
            coords[label] = (label, list(_AXIS_LABELS))
        out = dict(attrs or {})
        if self.width is not None:
            out["width"] = self.width
        return xr.Dataset(variables, coords=coords,
                          attrs={k: _xarray_attr(v) for k, v in out.items()})


def _trailing_dims(field: str, shape: tuple[int, ...]) -> tuple[str, ...]:
    """Dimension names of the axes after z: vectors ``component``, tensors ``row``,
    ``column``; other shapes ``<field>_axis<k>``."""
    if shape == (3,):
        return ("component",)
    if shape == (3, 3):
        return ("row", "column")
    return tuple(f"{field}_axis{k + 1}" for k in range(len(shape)))


def _xarray_attr(value: Any) -> Any:
    """Provenance values as netCDF-storable attributes (mappings and lists as JSON)."""
    if isinstance(value, (str, int, float, np.integer, np.floating, np.ndarray)):
        return value
    if isinstance(value, (bool, np.bool_)):
        return int(value)
    if value is None:
        return "None"
    return json.dumps(value, default=str)


def _encode_attr(value: Any) -> Any:
    """Convert a provenance value to something HDF5 stores; mappings become JSON strings."""
    if value is None:
        return "None"
    if isinstance(value, (str, bool, int, float, np.integer, np.floating, np.bool_)):
        return value
    if isinstance(value, Mapping):
        return "json:" + json.dumps(value, default=float)
    array = np.asarray(value)
    if array.dtype.kind in "biuf":
        return array
    return "json:" + json.dumps(list(value), default=str)


def _decode_attr(value: Any) -> Any:
    if isinstance(value, bytes):
        value = value.decode()
    if isinstance(value, str):
        if value.startswith("json:"):
            return json.loads(value[5:])
        return None if value == "None" else value
    if isinstance(value, np.ndarray):
        return value
    if isinstance(value, np.generic):
        return value.item()
    return value


class Profiles:
    """A collection of :class:`ProfileSet` (one per width) plus the run's provenance.

    Parameters
    ----------
    sets : iterable of ProfileSet
        Distinct names.
    provenance : mapping, optional
        Run parameters and provenance (seed, theta, N, box, averaging window, snapshot
        interval, ...), stored as root attributes. Values: str, bool, int, float, numeric
        sequences, or mappings (stored as JSON).
    source : str
        What produced the profiles, e.g. ``"dem-coarse-graining"`` or ``"solver"``.

    Examples
    --------
    >>> p = Profiles.read("run.h5")                        # doctest: +SKIP
    >>> p.width(0.05)["volume_fraction"]                   # doctest: +SKIP
    """

    def __init__(self, sets: Iterable[ProfileSet], provenance: Mapping[str, Any] | None = None,
                 source: str = "unknown"):
        sets = list(sets)
        if not sets:
            raise ProfilesFormatError("Profiles needs at least one ProfileSet")
        names = [s.name for s in sets]
        if len(set(names)) != len(names):
            raise ProfilesFormatError(f"duplicate profile set names {names}")
        for s in sets:
            if not isinstance(s, ProfileSet):
                raise ProfilesFormatError(f"expected ProfileSet, got {type(s).__name__}")
        self.sets: dict[str, ProfileSet] = {s.name: s for s in sets}
        self.provenance: dict[str, Any] = dict(provenance or {})
        self.source = str(source)

    # ------------------------------------------------------------------ access
    @property
    def names(self) -> list[str]:
        """Profile set (group) names."""
        return list(self.sets)

    @property
    def widths(self) -> list[float | None]:
        """Coarse-graining widths of the sets (None for a continuum set)."""
        return [s.width for s in self.sets.values()]

    def __getitem__(self, name: str) -> ProfileSet:
        try:
            return self.sets[name]
        except KeyError:
            raise KeyError(f"no profile set {name!r}; available: {self.names}") from None

    def __iter__(self):
        return iter(self.sets.values())

    def __len__(self) -> int:
        return len(self.sets)

    def width(self, w: float | None = None) -> ProfileSet:
        """The set with coarse-graining width ``w`` (relative tolerance 1e-9).

        With ``w=None`` and a single set, that set.
        """
        if w is None:
            if len(self.sets) == 1:
                return next(iter(self.sets.values()))
            raise KeyError(f"several profile sets {self.names}; pass a width")
        for s in self.sets.values():
            if s.width is not None and abs(s.width - w) <= 1e-9 * max(abs(w), 1.0):
                return s
        raise KeyError(f"no profile set with width {w!r}; widths: {self.widths}")

    # --------------------------------------------------------------------- I/O
    def write(self, path: str | os.PathLike) -> None:
        """Write to an HDF5 file atomically (temp file in the same directory, then rename)."""
        import h5py

        from . import __version__ as version

        path = os.fspath(path)
        directory = os.path.dirname(os.path.abspath(path))
        if not os.path.isdir(directory):
            raise FileNotFoundError(f"directory {directory!r} for profiles file does not exist")
        with atomic_path(path, suffix=".h5.tmp") as tmp:
            # format 1.8 objects: checksummed metadata (older files: none)
            with h5py.File(tmp, "w", libver=("v108", "latest")) as f:
                for key, value in self.provenance.items():
                    f.attrs[key] = _encode_attr(value)
                f.attrs["schema"] = SCHEMA_NAME
                f.attrs["schema_version"] = SCHEMA_VERSION
                f.attrs["source"] = self.source
                f.attrs.setdefault("package_version", version)
                f.attrs.setdefault("created", _dt.datetime.now(_dt.timezone.utc).isoformat())
                for s in self.sets.values():
                    _write_set(f, s)
                f.attrs[DIGEST_ATTRIBUTE] = _content_digest(f)

    def to_xarray(self, width: float | None = None):
        """One set as an ``xarray.Dataset`` (:meth:`ProfileSet.to_xarray`), with the
        provenance, ``source`` and the schema as attributes.

        Parameters
        ----------
        width : float, optional
            Coarse-graining width of the set (as :meth:`width`; None for a single set).

        Raises
        ------
        ImportError
            xarray is not installed.
        KeyError
            No set of that width, or several sets and no width.
        """
        attrs = {**self.provenance, "source": self.source, "schema": SCHEMA_NAME,
                 "schema_version": SCHEMA_VERSION}
        return self.width(width).to_xarray(attrs)

    @classmethod
    def read(cls, path: str | os.PathLike) -> "Profiles":
        """Read a profiles file written by :meth:`write`.

        Raises
        ------
        FileNotFoundError
            The file does not exist.
        ProfilesFormatError
            Not an HDF5 file, wrong schema, or a group lacks a required field or has a
            malformed one (the message names file, group and field).
        """
        import h5py

        path = os.fspath(path)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"profiles file {path!r} does not exist")
        try:
            f = h5py.File(path, "r")
        except OSError as exc:
            raise ProfilesFormatError(f"{path!r} is not a readable HDF5 file ({exc})") from None
        try:
            with f:
                return cls._read_open(f, path)
        except (OSError, RuntimeError, KeyError) as exc:  # damaged metadata (checksums)
            raise ProfilesFormatError(f"{path!r} is corrupted or unreadable ({exc})") from None

    @classmethod
    def _read_open(cls, f, path: str) -> "Profiles":
        import h5py

        schema = _decode_attr(f.attrs.get("schema", None))
        if schema != SCHEMA_NAME:
            raise ProfilesFormatError(
                f"{path!r}: root attribute 'schema' is {schema!r}, expected {SCHEMA_NAME!r}")
        version = _decode_attr(f.attrs.get("schema_version", None))
        if version not in _READABLE_VERSIONS:
            raise ProfilesFormatError(f"{path!r}: schema_version {version!r} is not "
                                      f"supported (expected one of {_READABLE_VERSIONS})")
        provenance = {k: _decode_attr(v) for k, v in f.attrs.items()
                      if k not in ("schema", "schema_version", "source", DIGEST_ATTRIBUTE)}
        source = _decode_attr(f.attrs.get("source", "unknown"))
        sets = []
        for name, group in f.items():
            if not isinstance(group, h5py.Group):
                raise ProfilesFormatError(f"{path!r}: root member {name!r} is not a group")
            fields, units = {}, {}
            for field, ds in group.items():
                if not isinstance(ds, h5py.Dataset):
                    raise ProfilesFormatError(
                        f"{path!r}: group {name!r} member {field!r} is not a dataset")
                if version >= 2 and field != "z" and _is_scale(ds):
                    continue
                try:
                    fields[field] = ds[()]
                except OSError as exc:  # a checksum mismatch, or damaged storage
                    raise ProfilesFormatError(
                        f"{path!r}: group {name!r} field {field!r} is corrupted or "
                        f"unreadable ({exc})") from None
                units[field] = _decode_attr(ds.attrs.get("units", ""))
            width = group.attrs.get("width", None)
            try:
                sets.append(ProfileSet(fields, None if width is None else float(width),
                                       name=name, units=units))
            except ProfilesFormatError as exc:
                raise ProfilesFormatError(f"{path!r}: {exc}") from None
        if not sets:
            raise ProfilesFormatError(f"{path!r}: file contains no profile set (group)")
        # (after the structure: a file edited by hand gets the message that says what is wrong)
        if DIGEST_ATTRIBUTE in f.attrs:
            stored = _decode_attr(f.attrs[DIGEST_ATTRIBUTE])
            if stored != _content_digest(f):
                raise ProfilesFormatError(
                    f"{path!r}: content does not match its checksum ({DIGEST_ATTRIBUTE}): "
                    "the file is corrupted or was changed after writing")
        return cls(sets, provenance=provenance, source=source)


def _write_set(f, s: ProfileSet) -> None:
    """One group: the fields with checksums, ``z`` and the axis labels as dimension scales."""
    import h5py

    group = f.create_group(s.name)
    if s.width is not None:
        group.attrs["width"] = s.width
    scales = {}
    for label in DIMENSION_LABELS:
        ds = group.create_dataset(label, data=np.array(_AXIS_LABELS, dtype=h5py.string_dtype()))
        ds.make_scale(label)
        scales[label] = ds
    for field, values in s.fields.items():
        # one chunk per field (the checksum needs chunked storage; h5py's guessed chunks pad
        # a profile's few hundred rows by a third)
        chunks = tuple(max(1, n) for n in np.shape(values)) or None
        ds = group.create_dataset(field, data=values, fletcher32=True, chunks=chunks)
        ds.attrs["units"] = s.units_of(field)
        spec = FIELD_SPECS.get(field)
        ds.attrs["description"] = spec.description if spec else ""
        if field == "z":
            ds.make_scale("z")
            scales["z"] = ds
    for field in s.fields:
        if field == "z":
            continue
        ds = group[field]
        ds.dims[0].attach_scale(scales["z"])
        for axis, dim in enumerate(_trailing_dims(field, ds.shape[1:]), start=1):
            if dim not in scales:
                scales[dim] = group.create_dataset(dim, data=np.arange(ds.shape[axis]))
                scales[dim].make_scale(dim)
            ds.dims[axis].attach_scale(scales[dim])


def _is_scale(ds) -> bool:
    value = ds.attrs.get("CLASS", b"")
    return (value.decode() if isinstance(value, bytes) else str(value)) == "DIMENSION_SCALE"


def _attribute_bytes(value) -> bytes:
    if isinstance(value, bytes):
        return value
    if isinstance(value, str):
        return value.encode()
    array = np.asarray(value)
    if array.dtype.kind == "O":
        return "\x00".join(v.decode() if isinstance(v, bytes) else str(v)
                           for v in array.ravel()).encode()
    return f"{array.dtype.str}{array.shape}".encode() + np.ascontiguousarray(array).tobytes()


def _content_digest(f) -> str:
    """SHA-256 of every stored value and attribute of an open profiles file (names sorted;
    without the digest itself and HDF5's dimension-scale bookkeeping)."""
    import h5py

    digest = hashlib.sha256()

    def attributes(obj):
        for key in sorted(obj.attrs):
            if key == DIGEST_ATTRIBUTE or key in _SCALE_ATTRIBUTES:
                continue
            digest.update(b"\x01" + key.encode() + b"\x02" + _attribute_bytes(obj.attrs[key]))

    attributes(f)
    for name in sorted(f):
        group = f[name]
        digest.update(b"\x03" + name.encode())
        if not isinstance(group, h5py.Group):
            continue
        attributes(group)
        for field in sorted(group):
            ds = group[field]
            digest.update(b"\x04" + field.encode())
            if isinstance(ds, h5py.Dataset):
                attributes(ds)
                digest.update(_attribute_bytes(ds[()]))
    return digest.hexdigest()
