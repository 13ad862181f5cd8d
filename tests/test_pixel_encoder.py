"""experiments.pixel_encoder: the pixel encoder is an ordinary jvf.encoder checkpoint whose tokens are exactly the
layer-normed PCA projections of the patches (oracle: numpy's PCA of the same patches); and the by-colour block probes
that the experiment reports (jvf.evaluate.probe_metrics) score only colours seen in two held-out layouts."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.pixel_encoder import PixelError, pixel_encoder
from jvf import encoder as enc
from jvf import pipeline


def test_pixel_encoder_tokens_are_the_layer_normed_pca_of_each_patch():
    cfg = pipeline.get_config("tiny").encoder  # 16 px, patch 4: 48-D patches, width 32
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (40, cfg.image_size, cfg.image_size, 3), dtype=np.uint8)
    params, stats = pixel_encoder(cfg, frames, jax.random.key(0))
    # oracle: PCA by SVD of the centred patches (independent of the eigh path the experiment uses)
    x = np.stack([np.asarray(enc.patchify(cfg, enc.normalize_pixels(jnp.asarray(f)))) for f in frames])
    x = x.reshape(-1, x.shape[-1]).astype(np.float64)  # [F*N, 48]
    mean = x.mean(0)
    _, sv, vt = np.linalg.svd(x - mean, full_matrices=False)
    basis = vt[:cfg.width].T  # [48, 32], up to the sign of each column
    w = np.asarray(params["patch"]["w"], np.float64)
    assert np.allclose(np.abs(np.sum(w * basis, 0)), 1.0, atol=1e-4)  # the same directions
    assert stats["pca_variance_kept"] == pytest.approx(float((sv[:cfg.width] ** 2).sum() / (sv ** 2).sum()),
                                                       rel=1e-6)
    f = jnp.asarray(frames[3])
    z = np.asarray(enc.encode(params, cfg, f))  # [N, 32]
    proj = np.asarray(enc.patchify(cfg, enc.normalize_pixels(f)), np.float64) @ w - mean @ w
    ref = (proj - proj.mean(-1, keepdims=True)) / np.sqrt(proj.var(-1, keepdims=True) + 1e-6)
    assert np.abs(z - ref).max() < 1e-3
    assert z.shape == (cfg.num_tokens, cfg.dim)


def test_pixel_encoder_refuses_a_width_above_the_patch_dimension():
    cfg = dataclasses.replace(pipeline.get_config("tiny").encoder, width=64, heads=2)  # 64 > 48
    with pytest.raises(PixelError, match="exceeds the patch dimension 48"):
        pixel_encoder(cfg, np.zeros((2, 16, 16, 3), np.uint8), jax.random.key(0))


def test_block_probes_score_only_colours_seen_in_two_held_out_layouts():
    """A block seen in a single held-out episode barely moves; R^2 over that variance is noise (it read -5e6 on
    the pick data), so such a colour is left out of blocks_xyz_by_color. The probe targets come from ``objects``:
    colour c's block sits at x = 0.1 c + episode offset, so every scored colour is linearly readable."""
    from jvf import evaluate

    cfg = pipeline.get_config("tiny").encoder
    rng = np.random.default_rng(1)

    def episodes(colors):  # colors [E, 3] palette index per block -> the data dict probe_metrics reads
        E, T1 = len(colors), 6
        objects = np.zeros((E, T1, 10), np.float32)
        for e, cs in enumerate(colors):
            for j, c in enumerate(cs):
                objects[e, :, 3 * j:3 * j + 3] = (0.1 * c + rng.normal(0, 0.05), 0.02 * e, 0.02)
        return {"images": jnp.asarray(rng.integers(0, 256, (E, T1, 16, 16, 3), dtype=np.uint8)),
                "states": jnp.asarray(rng.normal(size=(E, T1, 7)).astype(np.float32)),
                "objects": jnp.asarray(objects), "valid": jnp.full((E,), T1 - 1, jnp.int32),
                "block_colors": jnp.asarray(np.asarray(colors, np.int32))}

    train = episodes([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3], [0, 1, 5], [0, 2, 5]])
    held = episodes([[0, 1, 2], [0, 1, 5]])  # 0 and 1 in both held-out episodes, 2 and 5 in one each
    params = enc.init(jax.random.key(0), cfg)
    out = evaluate.probe_metrics(params, cfg, train, held, n_train=64, n_test=32)
    assert set(out["trained_blocks_xyz_per_color"]) == {"red", "green"}
    assert set(out["random_blocks_xyz_per_color"]) == {"red", "green"}
