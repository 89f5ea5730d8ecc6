"""Glob3R matching head: shapes, batching of references, equivariance, refiner pieces, checkpoints."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from glob3r_ns.models.checkpoint import CheckpointError, load_matching_head, save_matching_head
from glob3r_ns.models.matching_head import MatchingHead, MatchingHeadConfig
from glob3r_ns.models.pi3x import Pi3X, Pi3XConfig
from glob3r_ns.models.refinement import Refiner, level_grid

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def models() -> tuple[Pi3X, MatchingHead]:
    torch.manual_seed(0)
    backbone = Pi3X(Pi3XConfig.tiny()).eval()
    head = MatchingHead(MatchingHeadConfig.tiny()).eval()
    with torch.no_grad():  # non-trivial refiners (they start as the identity update)
        for r in head.refiners:
            r.out.weight.normal_(0, 0.1)
    return backbone, head


@pytest.fixture(scope="module")
def window(models):
    backbone, _ = models
    x = torch.rand(1, 4, 3, 28, 42, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        out = backbone(x)
    return x[0], out


def test_shapes_and_levels(models, window) -> None:
    _, head = models
    x, out = window
    with torch.no_grad():
        pred = head(out.tokens, out.encoder_layers, x, out.grid, torch.tensor([0, 2]))
    assert pred.similarity.shape == (8, 6, 6)
    assert [tuple(w.shape) for w in pred.warps] == [
        (8, 2, 7, 11),
        (8, 2, 7, 11),
        (8, 2, 14, 21),
        (8, 2, 28, 42),
    ]
    assert [tuple(c.shape) for c in pred.conf_logits] == [
        (8, 1, 7, 11),
        (8, 1, 7, 11),
        (8, 1, 14, 21),
        (8, 1, 28, 42),
    ]
    assert pred.warp.shape == (8, 2, 28, 42)
    assert float(pred.confidence.min()) >= 0 and float(pred.confidence.max()) <= 1
    # similarity is cos / tau: bounded by 1 / 0.1, and a frame matched to itself peaks at 10 on the diagonal
    assert float(pred.similarity.abs().max()) <= 10 + 1e-4
    torch.testing.assert_close(torch.diagonal(pred.similarity[0]), torch.full((6,), 10.0), atol=1e-4, rtol=0)


def test_several_references_equal_single_reference_runs(models, window) -> None:
    _, head = models
    x, out = window
    with torch.no_grad():
        both = head(out.tokens, out.encoder_layers, x, out.grid, torch.tensor([1, 3]))
        one = head(out.tokens, out.encoder_layers, x, out.grid, torch.tensor([3]))
    for a, b in zip(both.warps, one.warps):
        torch.testing.assert_close(a[4:], b, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(both.conf_logits[-1][4:], one.conf_logits[-1], atol=1e-5, rtol=1e-5)


def test_permutation_equivariance_over_frames(models) -> None:
    backbone, head = models
    x = torch.rand(1, 3, 3, 28, 42, generator=torch.Generator().manual_seed(5))
    perm = torch.tensor([2, 0, 1])  # new frame n is old frame perm[n]
    with torch.no_grad():
        a_out, b_out = backbone(x), backbone(x[:, perm])
        a = head(a_out.tokens, a_out.encoder_layers, x[0], a_out.grid, torch.tensor([0]))
        b = head(
            b_out.tokens, b_out.encoder_layers, x[0, perm], b_out.grid, torch.tensor([1])
        )  # old 0 is new 1
    torch.testing.assert_close(b.warp, a.warp[perm], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(b.conf_logits[-1], a.conf_logits[-1][perm], atol=1e-4, rtol=1e-4)


def test_refiner_starts_as_identity_and_correlation_matches_brute_force() -> None:
    torch.manual_seed(0)
    r = Refiner(fine_channels=6, hidden=8, blocks=1, corr_window=3)
    fa, fb = torch.randn(1, 6, 5, 7), torch.randn(1, 6, 5, 7)
    warp = level_grid(5, 7, torch.device("cpu"))[None]
    logit = torch.zeros(1, 1, 5, 7)
    w2, l2 = r(fa, fb, warp, logit)
    torch.testing.assert_close(w2, warp)
    torch.testing.assert_close(l2, logit)
    corr = r.local_correlation(fa, fb, warp)  # warp at pixel centres: exact integer neighbours
    assert corr.shape == (1, 9, 5, 7)
    pad = torch.nn.functional.pad(fb, (1, 1, 1, 1))
    for n, (dy, dx) in enumerate([(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)]):
        shifted = pad[:, :, 1 + dy : 6 + dy, 1 + dx : 8 + dx]
        torch.testing.assert_close(corr[:, n], (fa * shifted).sum(1) / 6**0.5, atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="odd"):
        Refiner(6, 8, 1, corr_window=4)


def test_fourier_embedding_is_fixed_and_saved(tmp_path: Path, models) -> None:
    _, head = models
    again = MatchingHead(MatchingHeadConfig.tiny())
    torch.testing.assert_close(again.fourier_W, head.fourier_W)
    assert "fourier_W" in head.state_dict() and not again.fourier_W.requires_grad
    e = head.fourier(torch.tensor([[0.3, -0.2]]))
    assert e.shape == (1, 32)
    torch.testing.assert_close(e[:, :16] ** 2 + e[:, 16:] ** 2, torch.ones(1, 16))


def test_checkpoint_round_trip_and_errors(tmp_path: Path, models, window) -> None:
    _, head = models
    x, out = window
    path = save_matching_head(head, tmp_path / "head.pt")
    loaded = load_matching_head(path)
    assert loaded.config == head.config
    with torch.no_grad():
        a = head(out.tokens, out.encoder_layers, x, out.grid, torch.tensor([0]))
        b = loaded(out.tokens, out.encoder_layers, x, out.grid, torch.tensor([0]))
    torch.testing.assert_close(a.warp, b.warp)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_matching_head(tmp_path / "missing.pt")
    state = head.state_dict()
    state["proj.weightt"] = state.pop("proj.weight")
    torch.save(
        {"model": state, "head_config": torch.load(path, weights_only=True)["head_config"]},
        tmp_path / "bad.pt",
    )
    with pytest.raises(
        CheckpointError, match=r"missing \(first: proj\.weight\).*unexpected \(first: proj\.weightt\)"
    ):
        load_matching_head(tmp_path / "bad.pt")
    torch.save({"weights": 1}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a matching-head checkpoint"):
        load_matching_head(tmp_path / "other.pt")


def test_full_size_head_builds_on_meta() -> None:
    with torch.device("meta"):
        head = MatchingHead()
    n = sum(p.numel() for p in head.parameters())
    assert 90e6 < n < 110e6
    assert head.match_decoder.projects.weight.shape == (1024, 2048) and len(head.match_decoder.blocks) == 5
    assert [m.out_channels for m in head.dpt.projects] == [256, 512, 1024, 1024]
    assert head.dpt.layer_rn[0].out_channels == 256
    assert [r.corr_window for r in head.refiners] == [7, 3, 0]
