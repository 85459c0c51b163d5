"""Sparse convolution: equality with a masked dense convolution (forward and backward)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from v2x_ahd_ros.model.sparse_conv import (
    SparseConv2d,
    SparseTensor,
    SubMConv2d,
    check_backend,
    from_dense,
    get_rulebook,
    resolve_backend,
    rulebook_conv,
    sparse_block,
    spconv_available,
)


def random_sites(b: int, h: int, w: int, c: int, p: float, seed: int, dtype=torch.float32):
    """A sparse input with active sites on every border (edge handling) and in every sample."""
    g = torch.Generator().manual_seed(seed)
    mask = torch.rand(b, h, w, generator=g) < p
    mask[:, 0, 0] = mask[:, -1, -1] = mask[:, 0, -1] = mask[:, -1, 0] = True
    mask[0, h // 2, :] = True
    coords = mask.nonzero()
    perm = torch.randperm(coords.shape[0], generator=g)  # order must not matter
    coords = coords[perm].contiguous()
    feats = torch.randn(coords.shape[0], c, generator=g, dtype=dtype)
    return SparseTensor(feats, coords, (h, w), b), mask


def dense_of(x: SparseTensor) -> torch.Tensor:
    return x.to_dense()


@pytest.mark.parametrize("hw", [(9, 11), (16, 12)])
def test_subm_matches_masked_dense_conv_forward_and_backward(hw):
    h, w = hw
    x, mask = random_sites(3, h, w, 5, 0.25, seed=1)
    conv = SubMConv2d(5, 7, 3, backend="torch")
    feats = x.features.clone().requires_grad_(True)
    y = conv(x.replace_features(feats))
    assert torch.equal(y.coords, x.coords)  # outputs exactly at the input sites
    grad_out = torch.randn(y.features.shape, generator=torch.Generator().manual_seed(2))
    (y.features * grad_out).sum().backward()

    dense_in = x.to_dense().clone().requires_grad_(True)
    w_ref = conv.weight.detach().clone().requires_grad_(True)
    ref = F.conv2d(dense_in, w_ref, padding=1) * mask[:, None]
    g_dense = SparseTensor(grad_out, y.coords, (h, w), 3).to_dense()
    (ref * g_dense).sum().backward()

    b, yy, xx = x.coords.unbind(1)
    torch.testing.assert_close(y.to_dense(), ref, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(feats.grad, dense_in.grad[b, :, yy, xx], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(conv.weight.grad, w_ref.grad, atol=1e-4, rtol=1e-5)


@pytest.mark.parametrize("hw", [(9, 11), (16, 12)])
def test_strided_matches_masked_dense_conv_forward_and_backward(hw):
    h, w = hw
    x, mask = random_sites(2, h, w, 4, 0.15, seed=3)
    conv = SparseConv2d(4, 6, 3, stride=2, padding=1, backend="torch")
    feats = x.features.clone().requires_grad_(True)
    y = conv(x.replace_features(feats))

    out_mask = F.max_pool2d(mask[:, None].float(), 3, stride=2, padding=1)[:, 0] > 0
    assert y.spatial_shape == tuple(out_mask.shape[1:])
    # output sites: every cell whose 3x3 window touches an active input, in (b, y, x) order
    assert torch.equal(y.coords, out_mask.nonzero())

    grad_out = torch.randn(y.features.shape, generator=torch.Generator().manual_seed(4))
    (y.features * grad_out).sum().backward()
    dense_in = x.to_dense().clone().requires_grad_(True)
    w_ref = conv.weight.detach().clone().requires_grad_(True)
    ref = F.conv2d(dense_in, w_ref, stride=2, padding=1) * out_mask[:, None]
    g_dense = SparseTensor(grad_out, y.coords, y.spatial_shape, 2).to_dense()
    (ref * g_dense).sum().backward()

    b, yy, xx = x.coords.unbind(1)
    torch.testing.assert_close(y.to_dense(), ref, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(feats.grad, dense_in.grad[b, :, yy, xx], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(conv.weight.grad, w_ref.grad, atol=1e-4, rtol=1e-5)


def test_gradcheck_float64_subm_and_strided():
    x, _ = random_sites(2, 5, 6, 2, 0.3, seed=5, dtype=torch.float64)
    for conv in (SubMConv2d(2, 3, backend="torch"), SparseConv2d(2, 3, backend="torch")):
        conv = conv.double()
        w = conv.weight.detach().clone().requires_grad_(True)
        f = x.features.clone().requires_grad_(True)
        rulebook = get_rulebook(x, 3, conv.stride, conv.padding, conv.subm)
        assert torch.autograd.gradcheck(
            lambda f_, w_, rb=rulebook: rulebook_conv(f_, w_, rb), (f, w), eps=1e-6, atol=1e-7
        )


def test_custom_autograd_equals_plain_autograd():
    x, _ = random_sites(2, 12, 10, 4, 0.3, seed=6)
    conv = SparseConv2d(4, 5, backend="torch")
    rb = get_rulebook(x, 3, 2, 1, subm=False)
    grads = []
    for custom in (True, False):
        f = x.features.clone().requires_grad_(True)
        w = conv.weight.detach().clone().requires_grad_(True)
        out = rulebook_conv(f, w, rb, custom_autograd=custom)
        (out**2).sum().backward()
        grads.append((out.detach(), f.grad, w.grad))
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_subm_layers_share_one_rulebook_and_blocks_keep_sites():
    x, _ = random_sites(2, 10, 10, 3, 0.3, seed=7)
    net = torch.nn.Sequential(
        sparse_block(3, 8, subm=True, backend="torch"),
        sparse_block(8, 8, subm=True, backend="torch"),
    )
    y = net(x)
    assert y.cache is x.cache
    assert list(x.cache) == [("subm", 3)]  # built once, reused by the second layer
    assert torch.equal(y.coords, x.coords)
    # inactive sites stay exactly zero after BN + ReLU (BN acts on active rows only)
    dense = y.to_dense()
    inactive = x.to_dense().abs().sum(1) == 0
    assert torch.all(dense.permute(0, 2, 3, 1)[inactive] == 0)
    assert (y.features >= 0).all()


def test_empty_input_works_forward_and_backward():
    x = SparseTensor(torch.zeros(0, 4, requires_grad=True), torch.zeros(0, 3, dtype=torch.long),
                     (8, 8), 2)
    net = torch.nn.Sequential(
        sparse_block(4, 6, subm=True, backend="torch"),
        sparse_block(6, 8, subm=False, backend="torch"),
    ).train()
    y = net(x)
    assert y.features.shape == (0, 8) and y.spatial_shape == (4, 4)
    d = y.to_dense()
    assert d.shape == (2, 8, 4, 4) and torch.all(d == 0)
    d.sum().backward()
    assert x.features.grad.shape == (0, 4)


def test_batch_items_do_not_mix():
    x, _ = random_sites(2, 9, 9, 3, 0.3, seed=8)
    conv = SparseConv2d(3, 4, backend="torch")
    both = conv(x).to_dense()
    keep = x.coords[:, 0] == 1
    alone = SparseTensor(x.features[keep], x.coords[keep] * torch.tensor([0, 1, 1]), (9, 9), 1)
    torch.testing.assert_close(both[1:], conv(alone).to_dense())


def test_weights_are_conv2d_shaped_and_load_from_dense_conv():
    conv = torch.nn.Conv2d(3, 4, 3, padding=1, bias=False)
    sub = SubMConv2d(3, 4, backend="torch")
    assert sub.weight.shape == conv.weight.shape
    sub.load_state_dict(conv.state_dict())
    auto = SubMConv2d(3, 4, backend="auto")
    assert auto.state_dict().keys() == sub.state_dict().keys()
    x, mask = random_sites(1, 7, 7, 3, 0.4, seed=9)
    ref = conv(x.to_dense()) * mask[:, None]
    torch.testing.assert_close(sub(x).to_dense(), ref, atol=1e-5, rtol=1e-5)


def test_from_dense_round_trip():
    x, _ = random_sites(2, 6, 7, 3, 0.3, seed=10)
    y = from_dense(x.to_dense())
    torch.testing.assert_close(y.to_dense(), x.to_dense())
    assert x.to_dense(channels_last=True).is_contiguous(memory_format=torch.channels_last)


def test_backend_selection_on_cpu():
    cpu = torch.device("cpu")
    assert resolve_backend("auto", cpu) == "torch"
    assert resolve_backend("torch", cpu) == "torch"
    with pytest.raises(ValueError, match="valid backends: auto, torch, spconv"):
        check_backend("minkowski")
    if spconv_available():
        # installed: still refused on CPU (its CPU backward is broken, see compute notes)
        with pytest.raises(RuntimeError, match="only on CUDA"):
            resolve_backend("spconv", cpu)
    else:
        with pytest.raises(RuntimeError, match="spconv is not importable"):
            SubMConv2d(3, 4, backend="spconv")


def test_bad_inputs_are_rejected():
    with pytest.raises(ValueError, match="int64"):
        SparseTensor(torch.zeros(2, 3), torch.zeros(2, 3, dtype=torch.int32), (4, 4), 1)
    with pytest.raises(ValueError, match="2 feature rows but 3 coordinates"):
        SparseTensor(torch.zeros(2, 3), torch.zeros(3, 3, dtype=torch.long), (4, 4), 1)
    x, _ = random_sites(1, 5, 5, 3, 0.3, seed=11)
    with pytest.raises(ValueError, match="expected 4 input channels, got 3"):
        SubMConv2d(4, 4, backend="torch")(x)


def test_spconv_layout_permutation_is_found_by_shape():
    from v2x_ahd_ros.model.sparse_conv import to_spconv_layout

    w = torch.randn(8, 5, 3, 3)  # [Cout, Cin, kh, kw]
    krsc = to_spconv_layout(w, (8, 3, 3, 5))
    assert torch.equal(krsc[:, 1, 2, :], w[:, :, 1, 2])
    hwio = to_spconv_layout(w, (3, 3, 5, 8))
    assert torch.equal(hwio[1, 2], w[:, :, 1, 2].t())
    with pytest.raises(RuntimeError, match="does not match"):
        to_spconv_layout(w, (8, 9, 5))


def test_spconv_self_check_falls_back_or_raises(monkeypatch):
    # The spconv adapter cannot run here; this checks the safety net around it with a layer
    # whose spconv path gives wrong numbers: 'auto' warns and uses torch, 'spconv' raises.
    import v2x_ahd_ros.model.sparse_conv as sc

    class WrongSpconv(SubMConv2d):
        def _forward_spconv(self, x):
            y = self._forward_torch(SparseTensor(x.features, x.coords, x.spatial_shape,
                                                 x.batch_size))
            return y.replace_features(y.features * 2)

    x, mask = random_sites(1, 6, 6, 3, 0.4, seed=12)
    conv = WrongSpconv(3, 4, backend="auto")
    monkeypatch.setattr(sc, "_SPCONV_CHECK", {})
    with pytest.warns(UserWarning, match="spconv subm disabled, using the torch backend: max"):
        y = conv._forward_spconv_checked(x)
    torch.testing.assert_close(y.features, conv._forward_torch(x).features)
    monkeypatch.setattr(sc, "_SPCONV_CHECK", {})
    conv.backend = "spconv"
    with pytest.raises(RuntimeError, match="failed its check against the torch backend"):
        conv._forward_spconv_checked(x)


@pytest.mark.parametrize("subm", [True, False])
@pytest.mark.parametrize("p", [0.0, 0.05, 0.4])
def test_inference_neighbor_table_equals_rulebook(subm, p):
    # Without autograd the layers run from a neighbour table (one gather + one matmul); with
    # it, from the rulebook. Same sites, same order, same sums.
    x, _ = random_sites(3, 17, 23, 6, p, seed=11)
    if p == 0.0:
        x = SparseTensor(x.features[:0], x.coords[:0], x.spatial_shape, x.batch_size)
    conv = (SubMConv2d(6, 5, backend="torch") if subm
            else SparseConv2d(6, 5, backend="torch"))
    with torch.no_grad():
        fast = conv(x)
    slow = conv(x.replace_features(x.features.clone().requires_grad_(True)))
    assert slow.features.requires_grad and not fast.features.requires_grad
    assert torch.equal(fast.coords, slow.coords) and fast.spatial_shape == slow.spatial_shape
    torch.testing.assert_close(fast.features, slow.features.detach(), atol=1e-5, rtol=1e-5)
    assert ("subm_nb", 3) in x.cache if subm else ("conv_nb", 3, 2, 1) in x.cache


def test_inference_neighbor_table_chunks(monkeypatch):
    # more sites than one gather chunk: the chunked result is the unchunked one
    import v2x_ahd_ros.model.sparse_conv as sc

    x, _ = random_sites(2, 20, 20, 4, 0.5, seed=12)
    conv = SubMConv2d(4, 3, backend="torch")
    with torch.no_grad():
        whole = conv(x).features
        monkeypatch.setattr(sc, "_NEIGHBOR_CHUNK", 7)
        chunked = conv(x.replace_features(x.features)).features
    torch.testing.assert_close(chunked, whole, atol=1e-6, rtol=1e-6)
