"""The profiles file (rheology.profiles, docs/data-format.md): round trips and clear errors."""

import os

import h5py
import numpy as np
import pytest

from rheology import Profiles, ProfileSet, ProfilesFormatError
from rheology.profiles import FIELD_SPECS, REQUIRED_FIELDS, SCHEMA_NAME


def continuum_set(n=21):
    """A solver-like result: only the required fields, one set without a width."""
    z = np.linspace(0, 20, n)
    stress = np.zeros((n, 3, 3))
    stress[:, 2, 2] = 0.55 * np.cos(0.4) * (20 - z)
    stress[:, 0, 2] = stress[:, 2, 0] = -np.tan(0.4) * stress[:, 2, 2]
    velocity = np.zeros((n, 3))
    velocity[:, 0] = (20**1.5 - (20 - z) ** 1.5)
    return ProfileSet({"z": z, "volume_fraction": np.full(n, 0.55), "velocity": velocity,
                       "stress": stress, "shear_rate": 1.5 * np.sqrt(20 - z),
                       "inertial_number": np.full(n, 0.3)})


def dem_set(width, rng, n=15):
    fields = {name: rng.normal(size=(n,) + spec.trailing_shape)
              for name, spec in FIELD_SPECS.items()}
    fields["z"] = np.arange(n) * 0.05 - 0.2
    fields["velocity"][3] = np.nan  # undefined values survive
    fields["my_extra_field"] = rng.normal(size=(n, 2))
    return ProfileSet(fields, width=width, units={"my_extra_field": "d"})


def test_dem_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    provenance = {"seed": 7, "theta": 0.4, "theta_deg": 22.9, "N": 2000,
                  "box": np.array([20.0, 10.0]), "averaging_window": 500.0,
                  "snapshot_interval": 0.0025, "note": "test", "flag": True,
                  "nested": {"a": 1, "b": [1, 2]}}
    original = Profiles([dem_set(0.05, rng), dem_set(1.0, rng)], provenance=provenance,
                        source="dem-coarse-graining")
    path = tmp_path / "profiles.h5"
    original.write(path)
    assert os.listdir(tmp_path) == ["profiles.h5"]  # the temporary file is gone
    back = Profiles.read(path)
    assert back.names == ["w_0.05", "w_1"]
    assert back.widths == [0.05, 1.0]
    assert back.source == "dem-coarse-graining"
    # exact: float64 arrays and attributes stored in HDF5 and read back
    for w in (0.05, 1.0):
        a, b = original.width(w), back.width(w)
        assert a.keys() == b.keys()
        for key in a.keys():
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert back.width(1.0).units_of("my_extra_field") == "d"
    for key, value in provenance.items():
        if isinstance(value, np.ndarray):
            np.testing.assert_array_equal(back.provenance[key], value)
        else:
            assert back.provenance[key] == value, key
    assert "package_version" in back.provenance and "created" in back.provenance
    with h5py.File(path) as f:
        assert f.attrs["schema"] == SCHEMA_NAME
        assert f["w_1"].attrs["width"] == 1.0
        assert f["w_1/stress"].attrs["units"] == ("particle_mass * gravity_acceleration / "
                                                  "particle_diameter ** 2")
        assert "Eqs 10a" in f["w_1/stress"].attrs["description"]
        assert f["w_1/stress"].shape == (15, 3, 3)


def test_fields_are_stored_without_padding(tmp_path):
    # a checksummed field is one chunk of its own size: the file holds the data, its
    # checksums and metadata, not a third more of padding (h5py's guessed chunks)
    rng = np.random.default_rng(1)
    path = tmp_path / "profiles.h5"
    Profiles([dem_set(1.0, rng, n=423)]).write(path)
    with h5py.File(path) as f:
        for name, ds in f["w_1"].items():
            if ds.dtype.kind == "f":
                assert ds.fletcher32, name
                assert ds.id.get_storage_size() <= ds.size * ds.dtype.itemsize + 8, name


def test_continuum_profile_fits_the_same_schema(tmp_path):
    solution = Profiles([continuum_set()], provenance={"rheology": "mu-i"}, source="solver")
    path = tmp_path / "solution.h5"
    solution.write(path)
    back = Profiles.read(path)
    single = back.width()
    assert single.name == "continuum" and single.width is None
    assert set(single.keys()) == set(REQUIRED_FIELDS)
    np.testing.assert_array_equal(single["stress"], solution.width()["stress"])  # stored and read back
    with h5py.File(path) as f:
        assert "width" not in f["continuum"].attrs


def test_rewrite_replaces_atomically(tmp_path):
    path = tmp_path / "p.h5"
    Profiles([continuum_set(11)]).write(path)
    Profiles([continuum_set(31)]).write(path)
    assert Profiles.read(path).width()["z"].size == 31
    assert sorted(os.listdir(tmp_path)) == ["p.h5"]


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        Profiles.read(tmp_path / "nope.h5")
    text = tmp_path / "text.h5"
    text.write_text("not hdf5")
    with pytest.raises(ProfilesFormatError, match="not a readable HDF5 file"):
        Profiles.read(text)
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f.attrs["schema"] = "something-else"
    with pytest.raises(ProfilesFormatError, match="'schema' is 'something-else'"):
        Profiles.read(other)
    good = tmp_path / "good.h5"
    Profiles([continuum_set()]).write(good)
    with h5py.File(good, "a") as f:
        del f["continuum/stress"]
    with pytest.raises(ProfilesFormatError, match=r"good.h5.*'continuum'.*missing required "
                                                   r"field\(s\) \['stress'\]"):
        Profiles.read(good)
    Profiles([continuum_set()]).write(good)
    with h5py.File(good, "a") as f:
        del f["continuum/velocity"]
        f["continuum/velocity"] = np.zeros((21, 2))
    with pytest.raises(ProfilesFormatError, match=r"field 'velocity' has shape \(21, 2\), "
                                                   r"expected \('n', 3\)"):
        Profiles.read(good)
    Profiles([continuum_set()]).write(good)
    with h5py.File(good, "a") as f:
        f.attrs["schema_version"] = 99
    with pytest.raises(ProfilesFormatError, match="schema_version 99"):
        Profiles.read(good)
    with pytest.raises(FileNotFoundError, match="directory"):
        Profiles([continuum_set()]).write(tmp_path / "missing_dir" / "p.h5")


def test_invalid_sets_are_rejected():
    base = {k: v for k, v in continuum_set().fields.items()}
    with pytest.raises(ProfilesFormatError, match=r"missing required field\(s\) \['z'\]"):
        ProfileSet({k: v for k, v in base.items() if k != "z"})
    with pytest.raises(ProfilesFormatError, match="strictly increasing"):
        ProfileSet({**base, "z": base["z"][::-1]})
    with pytest.raises(ProfilesFormatError, match="has 20 points along z, expected 21"):
        ProfileSet({**base, "shear_rate": base["shear_rate"][:20]})
    with pytest.raises(ProfilesFormatError, match="width must be a positive"):
        ProfileSet(base, width=-1.0)
    with pytest.raises(ProfilesFormatError, match="not numeric"):
        ProfileSet({**base, "label": ["a"] * 21})
    with pytest.raises(ProfilesFormatError, match="duplicate profile set names"):
        Profiles([continuum_set(), continuum_set()])
    with pytest.raises(ProfilesFormatError, match="at least one"):
        Profiles([])
    profiles = Profiles([ProfileSet(base, width=0.05), ProfileSet(base, width=1.0)])
    with pytest.raises(KeyError, match="no profile set with width 0.5"):
        profiles.width(0.5)
    with pytest.raises(KeyError, match="no field 'fabric'"):
        profiles.width(1.0)["fabric"]
    with pytest.raises(KeyError, match="pass a width"):
        profiles.width()
    assert profiles.width(1.0)["stress"].flags.writeable is False


def test_coarse_grained_profiles_round_trip(tmp_path):
    from dem_reference.coarse_graining import CoarseGraining
    from dem_reference.snapshot import Contacts, Snapshot

    rng = np.random.default_rng(1)
    x = rng.uniform(0, 3, (30, 3))
    contacts = Contacts(i=np.array([0, 1]), j=np.array([1, 0]), is_base=np.array([False, True]),
                        force=rng.normal(size=(2, 3)), branch=np.array([x[0] - x[1], [0, 0, .5]]),
                        contact_point=np.zeros((2, 3)))
    snap = Snapshot(time=1.0, positions=x, velocities=rng.normal(size=(30, 3)),
                    angular_velocities=np.zeros((30, 3)), contacts=contacts, box=(3.0, 3.0))
    cg = CoarseGraining(box=(3, 3), z_min=-1, z_max=4, theta=0.4)
    cg.accumulate(snap)
    path = tmp_path / "cg.h5"
    cg.profiles(provenance={"seed": 5}).write(path)
    back = Profiles.read(path)
    assert back.provenance["seed"] == 5 and back.provenance["n_snapshots"] == 1
    assert back.provenance["theta_deg"] == pytest.approx(np.degrees(0.4))
    # exact: fields() repeats the same operations on the same sums in this process, and the
    # file holds the float64 values unchanged
    for w in (0.05, 1.0):
        for key in ("density", "stress", "fabric", "traction", "stress_lag_angle"):
            np.testing.assert_array_equal(back.width(w)[key], cg.fields(w)[key])
