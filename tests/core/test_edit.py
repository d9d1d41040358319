"""Swap (locality, feather), PCA sampling and reposing on the real Anny body."""
import numpy as np
import pytest
import torch

from core.model import NeuralAvatar
from core.workflow import feather_weights, repose, sample_codebooks, swap
from core.workflow.edit import ring_distances

from .workflow_fixtures import avatar, perturbed, workflow_model  # noqa: F401  (fixtures)


def _with(avatar, geometry, texture):
    return NeuralAvatar(avatar.body_vertices, avatar.faces, geometry, texture, avatar.sdf_decoder, avatar.rgb_decoder)


def _near_surface_points(avatar, count=40_000, seed=0):
    g = torch.Generator().manual_seed(seed)
    base = avatar.body_vertices[torch.randint(len(avatar.body_vertices), (count,), generator=g)]
    return base + 0.02 * torch.randn(count, 3, generator=g)


@pytest.mark.parametrize("rings", [0, 2])
def test_swap_is_local_and_copies_the_source(avatar, anny, rings):
    region = anny.regions["upper_body"]
    dst_g, dst_t = avatar.geometry_codebook.detach(), avatar.texture_codebook.detach()
    src_g, src_t = perturbed(dst_g, 1), perturbed(dst_t, 2)
    kept = dst_g.clone()
    geometry, texture = swap(dst_g, dst_t, src_g, src_t, region, feather_rings=rings, faces=anny.faces)
    assert torch.equal(dst_g, kept)
    swapped, source = _with(avatar, geometry, texture), _with(avatar, src_g, src_t)
    x = _near_surface_points(avatar)
    corners = avatar.query.local_coords(x).vertex_ids.numpy()
    distance = ring_distances(region, anny.faces, anny.vertex_count, rings + 2)
    outside = (distance[corners] < 0).all(1)  # beyond the region's (rings + 2)-ring
    inside = (distance[corners] == 0).all(1) & np.isin(corners, region).all(1)
    # all three corners inside and none on the region's border ring: the source's features
    border = ring_distances(np.setdiff1d(np.arange(anny.vertex_count), region), anny.faces, anny.vertex_count, 1)
    inside &= (border[corners] != 1).all(1)
    assert outside.sum() > 1000 and inside.sum() > 1000
    before, after, src = avatar.sdf(x), swapped.sdf(x), source.sdf(x)
    assert (after[outside] - before[outside]).abs().max() < 5e-4  # < 0.5 mm of SDF: the surface stays
    assert torch.allclose(after[inside], src[inside], atol=1e-6)
    assert (after[inside] - before[inside]).abs().max() > 1e-3  # the swap did something there


def test_feather_weights_fall_off(anny):
    region = anny.regions["head"]
    w = feather_weights(region, anny.vertex_count, 3, anny.faces)
    d = ring_distances(region, anny.faces, anny.vertex_count, 3)
    assert (w[region] == 1).all() and (w[d < 0] == 0).all()
    means = [w[d == k].mean() for k in (1, 2, 3)]
    assert 1 > means[0] > means[1] > means[2] > 0


def test_swap_refusals(anny):
    a = torch.zeros(anny.vertex_count, 32)
    with pytest.raises(ValueError, match="empty"):
        swap(a, a, a, a, [])
    with pytest.raises(ValueError, match="differ in shape"):
        swap(a, a, torch.zeros(10, 32), a, [1])
    with pytest.raises(ValueError, match="needs the body's faces"):
        swap(a, a, a, a, [1], feather_rings=2)
    with pytest.raises(ValueError, match=f"faces must be a non-empty .* the codebooks' {anny.vertex_count} vertices"):
        swap(a, a, a, a, [1], feather_rings=2, faces=anny.faces + anny.vertex_count)  # another body's faces
    with pytest.raises(ValueError, match="vertex ids must be integers, got float64"):
        swap(a, a, a, a, [1.7])  # not vertex 1
    # One kind off: that kind is the destination's, though the source's differs there.
    g, t = swap(a.numpy(), a.numpy(), a.numpy() + 1, a.numpy() + 2, [3], texture=False)
    assert isinstance(g, np.ndarray) and g[3].min() == 1 and g.sum() == 32 and np.array_equal(t, a.numpy())
    g, t = swap(a.numpy(), a.numpy(), a.numpy() + 1, a.numpy() + 2, [3], geometry=False)
    assert np.array_equal(g, a.numpy()) and t[3].min() == 2 and t.sum() == 64
    # an avatar's codebooks (Parameters) as the source or the destination: plain arrays back, no graph
    parameter = torch.nn.Parameter(a + 1)
    g, t = swap(a.numpy(), a.numpy(), parameter, parameter, [3])
    assert isinstance(g, np.ndarray) and g[3].min() == 1 and g.sum() == t.sum() == 32
    g, t = swap(parameter, parameter, a, a, [3])
    assert not g.requires_grad and not t.requires_grad and g[3].max() == 0 and g.sum() == t.sum() == (len(a) - 1) * 32
    # codebooks off the CPU (meta: a device without data) stay there, feathered or not
    on_device = torch.zeros(anny.vertex_count, 32, device="meta")
    for rings in (0, 2):
        g, t = swap(on_device, on_device, on_device, on_device, [3], feather_rings=rings, faces=anny.faces)
        assert g.device.type == t.device.type == "meta" and g.shape == on_device.shape


def test_sample_codebooks_seeded_and_independent(workflow_model, anny):
    from core.checkpoint import Checkpoint
    from core.model import Dictionary
    from core.train.pca import fit_pca

    checkpoint, _ = workflow_model
    # a 3-entry dictionary around the model's, so that PCA statistics exist
    geometry = torch.stack([perturbed(checkpoint.dictionary.geometry[0], s, 0.05) for s in range(3)])
    texture = torch.stack([perturbed(checkpoint.dictionary.texture[0], s + 9, 0.05) for s in range(3)])
    pca = {}
    for kind, book in (("geometry", geometry), ("texture", texture)):
        stats = fit_pca(book, 2)
        pca.update({f"{kind}_mean": stats.mean, f"{kind}_basis": stats.basis, f"{kind}_std": stats.std})
    many = Checkpoint(checkpoint.config, checkpoint.body, checkpoint.sdf_state, checkpoint.rgb_state,
                      Dictionary(geometry, texture), pca)
    g1, t1 = sample_codebooks(many, 1, 2)
    g2, t2 = sample_codebooks(many, 1, 3)
    assert torch.equal(g1, g2) and not torch.equal(t1, t2)
    assert g1.shape == (anny.vertex_count, 32)
    # Equal seeds (the panel's default 0/0): the two kinds' whitened PCA coordinates differ.
    from core.workflow.edit import pca_stats

    for seed in (0, 5):
        whitened = [torch.einsum("mf,dmf->d", book - stats.mean, stats.basis) / stats.std
                    for book, stats in zip(sample_codebooks(many, seed, seed),
                                           (pca_stats(many, "geometry"), pca_stats(many, "texture")))]
        assert not torch.allclose(whitened[0], whitened[1], atol=1e-3)
    with pytest.raises(ValueError, match="not a mask"):
        swap(g1, t1, g2, t2, np.zeros(anny.vertex_count, bool))
    for scale in (float("nan"), -1.0, float("inf")):
        with pytest.raises(ValueError, match="sample scale must be a finite number >= 0"):
            sample_codebooks(many, 1, 2, scale=scale)
    with pytest.raises(ValueError, match="no PCA statistics"):
        sample_codebooks(Checkpoint(checkpoint.config, checkpoint.body, checkpoint.sdf_state, checkpoint.rgb_state,
                                    checkpoint.dictionary), 0, 0)


def test_repose_moves_the_surface_with_the_body(avatar, anny):
    """The same codebooks on the same shape in two poses: a point at a fixed face, barycentre and
    offset along the face's normal keeps its SDF (the features ride their faces), while the
    point left where it was is far from the moved surface."""
    from core.synth.poses import pose_rotations

    rotations = pose_rotations(anny, anny.rest(), "wave", jitter=0.0, rng=np.random.default_rng(0))
    standing, waving = repose(avatar, body=anny), repose(avatar, body=anny, rotations=rotations)
    assert not torch.equal(waving.body_vertices, avatar.body_vertices)
    faces = torch.as_tensor(standing.faces)
    shift = (waving.body_vertices - standing.body_vertices).norm(dim=1)[faces].max(dim=1).values
    moved = torch.nonzero(shift > 0.05)[:, 0]  # the raised arm's faces
    assert len(moved) > 1000

    def probe(a):
        v = a.body_vertices[faces[moved]]
        n = torch.nn.functional.normalize(torch.linalg.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), dim=1)
        return v.mean(1) + 0.01 * n

    # Not exactly: the direction n the decoders see is in world axes, as in the paper. The shipped
    # model gives 0.04 mm here; the codebook zeroed, 4.5 mm; the old place, 36 cm.
    follows = (standing.sdf(probe(standing)) - waving.sdf(probe(waving))).abs().median()
    stays = (standing.sdf(probe(standing)) - waving.sdf(probe(standing))).abs().median()
    assert follows < 1e-3 and stays > 0.05, (follows, stays)
    with pytest.raises(ValueError, match="same body topology"):
        repose(avatar, torch.zeros(10, 3))
    # Its own decoders: casting it (or training it) leaves the original as it was.
    x = probe(standing)
    before = avatar.sdf(x)
    waving.double()
    assert waving.sdf(x.double()).dtype == torch.float64 and torch.equal(avatar.sdf(x), before)
    with pytest.raises(ValueError, match=r"rotations are one pose, \(J, 3, 3\), got shape \(1, \d+, 3, 3\)"):
        repose(avatar, body=anny, rotations=rotations[None])
