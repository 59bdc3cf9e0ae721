"""Procedural leaf atlas: shapes, coverage and layout."""

import numpy as np
import pytest

from leafpipe.scene import atlas

SIZE = 128


@pytest.fixture(scope="module")
def built():
    return atlas.build_atlas(SIZE)


@pytest.mark.parametrize("species", atlas.SPECIES)
def test_opacity_range_and_coverage(species):
    op = atlas.leaf_opacity(species, SIZE)
    assert op.shape == (SIZE, SIZE) and op.dtype == np.float32
    assert op.min() >= 0.0 and op.max() <= 1.0
    assert 0.3 <= op.mean() <= 0.75, f"{species} covers {op.mean():.3f} of its cell"
    # Anti-aliased: some edge texels are partially covered.
    partial = np.count_nonzero((op > 0.05) & (op < 0.95))
    assert partial > SIZE, f"{species}: only {partial} partially covered texels"
    # Nothing touches the cell border (mip filtering would bleed into the neighbour).
    border = np.concatenate([op[0, :], op[-1, :], op[:, 0], op[:, -1]])
    assert border.max() < 0.01


@pytest.mark.parametrize("species", atlas.SPECIES)
def test_stem_at_v0_tip_towards_v1(species):
    op = atlas.leaf_opacity(species, SIZE)
    # Near v = 0 only the thin petiole is covered, centred on u = 0.5.
    row = op[SIZE // 20]
    covered = np.flatnonzero(row > 0.5)
    assert covered.size and covered.size < SIZE // 20
    assert abs(covered.mean() - SIZE / 2) < SIZE / 16
    # The blade is wider in the upper part than at the petiole and reaches high v.
    assert op[int(0.9 * SIZE)].sum() > 0
    assert op[SIZE // 2].sum() > 5 * row.sum()


def test_species_differ(built):
    cells = [atlas.leaf_opacity(s, SIZE) for s in atlas.SPECIES]
    for i in range(3):
        for j in range(i + 1, 3):
            iou = np.minimum(cells[i], cells[j]).sum() / np.maximum(cells[i], cells[j]).sum()
            assert iou < 0.8, f"{atlas.SPECIES[i]} vs {atlas.SPECIES[j]}: IoU {iou:.2f}"


@pytest.mark.parametrize("species", atlas.SPECIES)
def test_detail_range_and_veins(species):
    det = atlas.leaf_albedo_variation(species, SIZE)
    assert det.shape == (SIZE, SIZE) and det.dtype == np.float32
    assert det.min() >= 0.6 and det.max() <= 1.0
    assert det.std() > 0.01          # not flat
    # The midrib (u = 0.5) is lighter than the blade beside it, at mid height.
    r = int(0.6 * SIZE)
    assert det[r, SIZE // 2 - 1: SIZE // 2 + 1].mean() > det[r, SIZE // 2 + SIZE // 10] + 0.03


def test_atlas_layout(built):
    opacity, detail = built
    assert opacity.shape == detail.shape == (SIZE, 3 * SIZE)
    for i, s in enumerate(atlas.SPECIES):
        u0, u1 = atlas.species_uv_rect(i)
        assert (u0, u1) == pytest.approx((i / 3, (i + 1) / 3))
        cols = slice(round(u0 * 3 * SIZE), round(u1 * 3 * SIZE))
        np.testing.assert_array_equal(opacity[:, cols], atlas.leaf_opacity(s, SIZE))
        np.testing.assert_array_equal(detail[:, cols], atlas.leaf_albedo_variation(s, SIZE))
    imgs = atlas.atlas_images(SIZE)
    assert imgs["opacity"].shape == (SIZE, 3 * SIZE, 1) and imgs["opacity"].flags.c_contiguous
    np.testing.assert_array_equal(imgs["detail"][..., 0], detail)


def test_bad_arguments():
    with pytest.raises(ValueError, match="maple, oak, birch"):
        atlas.leaf_opacity("elm")
    with pytest.raises(ValueError):
        atlas.species_uv_rect(3)
    with pytest.raises(ValueError):
        atlas.leaf_opacity("oak", 4)
