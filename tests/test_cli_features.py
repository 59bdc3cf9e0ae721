"""`leafpipe features` writes the arrays the issue names, equal to the library's values."""

import numpy as np

from conftest import MINIMAL_SHOT
from leafpipe.cli import main


def test_features_command(shot_file, tmp_path, capsys, backend_name):
    from leafpipe.config import load_shot
    from leafpipe.motion.features import compute_features

    path = shot_file(MINIMAL_SHOT)
    out = tmp_path / "f.npz"
    assert main(["features", str(path), "-o", str(out), "--leaves", "40", "--backend", backend_name]) == 0
    data = np.load(out)
    assert set(data.files) >= {"labels", "durations", "phases", "leaf_id"}
    assert data["labels"].shape == (40, 5) and data["leaf_id"].tolist() == list(range(40))
    assert np.all(np.diff(data["labels"], axis=1) >= 0)
    np.testing.assert_allclose(data["durations"].sum(axis=1), 1.0, atol=1e-6)
    ref = compute_features(3, np.arange(40, dtype=np.uint32), load_shot(path).shot.features)
    np.testing.assert_array_equal(ref.labels, data["labels"])
    assert not list(tmp_path.glob(".*tmp*"))
