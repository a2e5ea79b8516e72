"""Localized latent editing on a synthetic decoder whose latent rows move known regions."""

from __future__ import annotations

import numpy as np
import pytest

from vcm.errors import InputError
from vcm.formats import Topology
from vcm.models.latent_edit import (
    interpolate_latents,
    mix_latents,
    receptive_fields,
    region_colours,
)


class BumpBundle:
    """A linear 'autoencoder': latent row l moves vertices near centre l (Gaussian bump)."""

    def __init__(self, n_vertices: int = 200, centres=(20, 70, 120, 170), channels: int = 3):
        x = np.arange(n_vertices, dtype=np.float64)
        self.template = np.stack([x / n_vertices, np.zeros_like(x), np.zeros_like(x)], 1).astype(np.float32)
        self.weights = np.exp(-(((x[None] - np.asarray(centres)[:, None]) / 12.0) ** 2))  # [L, V]
        self.n_latent_vertices = len(centres)
        self.latent_vertices = np.asarray(centres)
        self.channels = channels
        self.topology = Topology(n_vertices, "edge", np.stack([x[:-1], x[1:]], 1).astype(np.int32))

    def decode(self, z: np.ndarray) -> np.ndarray:
        disp = np.einsum("lv,tlc->tvc", self.weights, z)  # channel c moves coordinate c
        return (self.template[None] + disp).astype(np.float32)

    def encode(self, positions: np.ndarray) -> np.ndarray:
        disp = positions - self.template[None]
        pinv = np.linalg.pinv(self.weights.T)  # [L, V]
        return np.einsum("lv,tvc->tlc", pinv, disp).astype(np.float32)


def test_receptive_fields_find_each_latent_vertex_region() -> None:
    b = BumpBundle()
    fields = receptive_fields(b)
    # Each vertex is owned by the latent vertex whose centre is nearest.
    nearest = np.abs(np.arange(200)[:, None] - b.latent_vertices[None]).argmin(axis=1)
    assert (fields.owner == nearest).mean() > 0.97
    rows = fields.table()
    assert [r["vertex"] for r in rows] == list(b.latent_vertices)
    assert sum(r["region_vertices"] for r in rows) == 200
    assert all(r["locality"] > 0.9 for r in rows)


def test_mix_changes_only_the_taken_region() -> None:
    b = BumpBundle()
    rng = np.random.default_rng(0)
    a = b.decode(rng.normal(size=(1, 4, 3)).astype(np.float32) * 0.05)
    c = b.decode(rng.normal(size=(1, 4, 3)).astype(np.float32) * 0.05)
    z = mix_latents(b.encode(a), b.encode(c), [2], b.n_latent_vertices)
    out = b.decode(z)[0]
    fields = receptive_fields(b)
    region = fields.owner == 2
    far = np.abs(np.arange(200) - 120) > 40
    assert np.abs(out[region] - c[0][region]).max() < np.abs(a[0][region] - c[0][region]).max()
    assert np.abs(out[far] - a[0][far]).max() < 1e-3 * np.abs(a[0] - c[0]).max() + 1e-6


def test_interpolate_endpoints_and_untouched_rows() -> None:
    b = BumpBundle()
    za = np.zeros((1, 4, 3), np.float32)
    zb = np.ones((1, 4, 3), np.float32)
    z = interpolate_latents(za, zb, [1, 3], 5, b.n_latent_vertices)
    assert z.shape == (5, 4, 3)
    np.testing.assert_allclose(z[0], za[0])
    np.testing.assert_allclose(z[-1, [1, 3]], zb[0, [1, 3]])
    np.testing.assert_allclose(z[:, [0, 2]], 0.0)
    np.testing.assert_allclose(z[2, 1], 0.5)


def test_bad_latent_vertex_is_a_user_error() -> None:
    z = np.zeros((1, 4, 3), np.float32)
    with pytest.raises(InputError, match="latent vertex 7 does not exist"):
        mix_latents(z, z, [7], 4)
    with pytest.raises(InputError):
        interpolate_latents(z, z, [], 3, 4)


def test_region_colours_distinct() -> None:
    cols = region_colours(np.arange(8), 8)
    assert cols.dtype == np.uint8 and len({tuple(c) for c in cols}) == 8
