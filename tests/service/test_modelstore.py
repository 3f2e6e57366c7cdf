from __future__ import annotations

import numpy as np
import pytest

from service.core.modelstore import ModelFileError, ModelStore


def test_save_then_load_round_trips(tmp_path):
    store = ModelStore(tmp_path / "models")
    rng = np.random.default_rng(0)
    components = rng.normal(size=(5, 20))
    scale = rng.uniform(size=20)
    path = store.save(
        3,
        components=components,
        feature_scale=scale,
        descriptor="motion@1",
        params={"n_components": np.int64(5), "beta_g": 0.3},
    )
    assert path == tmp_path / "models" / "3.npz"
    loaded = store.load(3)
    np.testing.assert_array_equal(loaded.components, components)
    np.testing.assert_array_equal(loaded.feature_scale, scale)
    assert loaded.params == {"n_components": 5, "beta_g": 0.3}
    assert loaded.descriptor == "motion@1"
    assert store.load(path).params == loaded.params
    x = rng.normal(size=(4, 20))
    np.testing.assert_allclose(loaded.transform(x), (x * scale) @ components.T)
    assert sorted(p.name for p in store.root.iterdir()) == ["3.npz"]


def test_shapes_that_do_not_fit_are_refused(tmp_path):
    with pytest.raises(ValueError, match="do not fit"):
        ModelStore(tmp_path).save(
            1, components=np.ones((2, 3)), feature_scale=np.ones(4), descriptor="vgpd@1"
        )
    assert list(tmp_path.iterdir()) == []


def test_truncated_or_missing_file_raises_model_file_error(tmp_path):
    store = ModelStore(tmp_path)
    store.save(1, components=np.ones((2, 3)), feature_scale=np.ones(3), descriptor="vgpd@1")
    data = store.path(1).read_bytes()
    store.path(2).write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelFileError):
        store.load(2)
    with pytest.raises(ModelFileError, match="not found"):
        store.load(7)


@pytest.mark.parametrize("bad", [0, -1, True, "1"])
def test_versions_are_positive_integers(tmp_path, bad):
    with pytest.raises(ValueError):
        ModelStore(tmp_path).path(bad)


def test_a_file_written_before_descriptors_reads_as_vgpd(tmp_path):
    # Revision-0001 model files hold no descriptor member: they are VGPD models.
    store = ModelStore(tmp_path)
    with store.path(1).open("wb") as fh:
        np.savez(
            fh,
            components=np.ones((2, 3)),
            feature_scale=np.ones(3),
            params_json=np.array("{}"),
            format_version=np.array(1),
        )
    assert store.load(1).descriptor == "vgpd@1"
