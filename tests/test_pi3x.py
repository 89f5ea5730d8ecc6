"""Pi3X: tiny random models for behaviour, the full-size model on the meta device for keys."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from glob3r_ns.models.checkpoint import (
    PI3X_CONSTANT_BUFFERS,
    PI3X_OPTIONAL_PREFIXES,
    CheckpointError,
    load_pi3x,
    load_strict,
    read_state_dict,
    resolve_checkpoint,
)
from glob3r_ns.models.pi3x import Pi3X, Pi3XConfig
from glob3r_ns.models.pi3x_heads import svd_orthogonalize
from glob3r_ns.models.preprocess import images_to_tensor, target_size
from glob3r_ns.models.rope import RoPE2D, patch_positions

torch.set_num_threads(1)
FIXTURE = Path(__file__).parent / "fixtures" / "pi3x_keys.json"


@pytest.fixture(scope="module")
def tiny() -> Pi3X:
    torch.manual_seed(0)
    model = Pi3X(Pi3XConfig.tiny()).eval()
    # Random layer scales and registers so that no branch is hidden by a near-zero init.
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("gamma") or "register" in name or "metric_token" in name:
                p.copy_(torch.randn_like(p) * 0.5)
    return model


def _images(n: int = 3, h: int = 28, w: int = 42, seed: int = 1) -> torch.Tensor:
    return torch.rand(1, n, 3, h, w, generator=torch.Generator().manual_seed(seed))


def test_output_shapes_and_conventions(tiny: Pi3X) -> None:
    with torch.no_grad():
        out = tiny(_images())
    assert out.camera_poses.shape == (1, 3, 4, 4)
    assert out.local_points.shape == out.points.shape == (1, 3, 28, 42, 3)
    assert out.conf.shape == (1, 3, 28, 42) and out.metric.shape == (1,)
    assert out.grid == (2, 3) and out.tokens.shape == (3, 5 + 6, 64)
    assert [e.shape for e in out.encoder_layers] == [(3, 6, 32)] * 3
    R, t = out.camera_poses[0, :, :3, :3], out.camera_poses[0, :, :3, 3]
    torch.testing.assert_close(R @ R.transpose(1, 2), torch.eye(3).expand(3, 3, 3), atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.det(R), torch.ones(3), atol=1e-5, rtol=0)
    assert (out.local_points[..., 2] > 0).all()  # depth positive
    assert torch.equal(out.camera_poses[0, :, 3], torch.tensor([0.0, 0, 0, 1]).expand(3, 4))
    # camera-to-world: world = R local + t (both already metric)
    world = torch.einsum("nij,nhwj->nhwi", R, out.local_points[0]) + t[:, None, None]
    torch.testing.assert_close(world, out.points[0], atol=1e-5, rtol=1e-5)


def test_metric_scale_multiplies_points_and_translation(tiny: Pi3X) -> None:
    x = _images()
    with torch.no_grad():
        out = tiny(x)
        bias = tiny.metric_head.bias.clone()
        tiny.metric_head.bias += float(np.log(2.0))
        try:
            out2 = tiny(x)
        finally:
            tiny.metric_head.bias.copy_(bias)
    torch.testing.assert_close(out2.metric, 2 * out.metric, rtol=1e-5, atol=0)
    torch.testing.assert_close(out2.local_points, 2 * out.local_points, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(
        out2.camera_poses[..., :3, 3], 2 * out.camera_poses[..., :3, 3], rtol=1e-5, atol=1e-6
    )


def test_permutation_equivariance(tiny: Pi3X) -> None:
    x = _images(n=4)
    perm = torch.tensor([2, 0, 3, 1])
    with torch.no_grad():
        a, b = tiny(x), tiny(x[:, perm])
    for name in ("camera_poses", "local_points", "points", "conf"):
        torch.testing.assert_close(getattr(b, name), getattr(a, name)[:, perm], atol=2e-5, rtol=1e-4)
    torch.testing.assert_close(b.metric, a.metric, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(b.tokens, a.tokens.reshape(4, -1, 64)[perm], atol=2e-5, rtol=1e-4)


def test_frames_interact_through_global_attention(tiny: Pi3X) -> None:
    x = _images(n=3)
    y = x.clone()
    y[:, 2] = torch.rand_like(y[:, 2])
    with torch.no_grad():
        a, b = tiny(x), tiny(y)
    assert (a.local_points[:, 0] - b.local_points[:, 0]).abs().max() > 1e-6  # frame 0 sees frame 2


def test_full_size_model_loads_official_keys_strictly_on_meta() -> None:
    shapes = json.loads(FIXTURE.read_text())
    state = {k: torch.empty(v, device="meta") for k, v in shapes.items()}
    with torch.device("meta"):
        model = Pi3X()
    report = load_strict(model, state, "fixture", PI3X_OPTIONAL_PREFIXES, PI3X_CONSTANT_BUFFERS)
    assert report.ok
    assert all(k.startswith(PI3X_OPTIONAL_PREFIXES) for k in report.skipped) and len(report.skipped) == 436
    assert len(model.state_dict()) == len(shapes) - 436
    assert model.decoder[35].attn.q_norm.weight.shape == (64,)


def test_wrong_keys_are_named() -> None:
    shapes = json.loads(FIXTURE.read_text())
    state = {k: torch.empty(v, device="meta") for k, v in shapes.items()}
    state["decoder.3.attn.qkv.weightx"] = state.pop("decoder.3.attn.qkv.weight")
    state["camera_head.fc_rot.weight"] = torch.empty(6, 512, device="meta")
    with torch.device("meta"):
        model = Pi3X()
    with pytest.raises(CheckpointError) as err:
        load_strict(model, state, "bad.safetensors", PI3X_OPTIONAL_PREFIXES)
    msg = str(err.value)
    assert "bad.safetensors" in msg and "decoder.3.attn.qkv.weight" in msg and "weightx" in msg
    assert "camera_head.fc_rot.weight model [9, 512] vs file [6, 512]" in msg


def test_safetensors_round_trip_and_missing_file(tmp_path: Path, tiny: Pi3X) -> None:
    from safetensors.torch import save_file

    path = tmp_path / "tiny.safetensors"
    save_file({k: v.contiguous() for k, v in tiny.state_dict().items()}, str(path))
    other = Pi3X(Pi3XConfig.tiny())
    load_strict(other, read_state_dict(path), str(path))
    x = _images()
    with torch.no_grad():
        torch.testing.assert_close(other(x).points, tiny(x).points)
    assert resolve_checkpoint(tmp_path, "tiny.safetensors") == path
    with pytest.raises(CheckpointError, match="does not exist"):
        load_pi3x(tmp_path / "nope.safetensors")
    with pytest.raises(
        CheckpointError, match=r"huggingface\.co/yyfz233/Pi3X/resolve/main/model\.safetensors"
    ):
        resolve_checkpoint("yyfz233/Pi3X", allow_download=False)  # no cache, no network used
    with pytest.raises(CheckpointError, match="does not fit"):
        load_pi3x(path)  # a tiny checkpoint does not fit the full model


def test_preprocessing_sizes() -> None:
    # 640x480: sqrt(255000 / 307200) scaling gives 583.1 x 437.3 -> 42 x 31 patches = 255192 px,
    # over budget, the width is the side beyond the aspect -> 41 x 31 patches.
    assert target_size(640, 480) == (574, 434)
    for w, h in [(1920, 1080), (480, 640), (100, 3000), (518, 518), (20, 20)]:
        tw, th = target_size(w, h)
        assert tw % 14 == 0 and th % 14 == 0 and tw * th <= 255_000
    with pytest.raises(ValueError, match="smaller than one 14x14 patch"):
        target_size(13, 400)
    img = np.zeros((30, 40, 3), np.uint8)
    img[:, 20:] = 255
    x = images_to_tensor([img], (56, 42))
    assert x.shape == (1, 3, 42, 56) and 0 <= float(x.min()) and float(x.max()) <= 1
    with pytest.raises(ValueError, match="smaller than one 14x14 patch"):
        images_to_tensor([np.zeros((10, 40, 3), np.uint8)], (56, 42))


def test_model_rejects_bad_sizes(tiny: Pi3X) -> None:
    with pytest.raises(ValueError, match="multiple of the patch size"):
        tiny(torch.rand(1, 2, 3, 20, 28))
    with pytest.raises(ValueError, match=r"\(B, N, 3, H, W\)"):
        tiny(torch.rand(2, 3, 28, 28))


def test_rope_is_relative() -> None:
    rope = RoPE2D(100.0)
    q, k = torch.randn(1, 1, 1, 8), torch.randn(1, 1, 1, 8)

    def dot(pq, pk):
        a = rope(q, torch.tensor([[pq]]))
        b = rope(k, torch.tensor([[pk]]))
        return float((a * b).sum())

    assert dot((3, 5), (1, 2)) == pytest.approx(dot((7, 9), (5, 6)), abs=1e-5)
    assert dot((0, 0), (0, 0)) == pytest.approx(float((q * k).sum()), abs=1e-6)
    assert abs(dot((3, 5), (1, 2)) - dot((3, 5), (2, 2))) > 1e-4
    pos = patch_positions(2, 2, 3, 5, torch.device("cpu"))
    assert pos.shape == (2, 11, 2) and pos[0, :5].abs().sum() == 0 and pos[0, 5].tolist() == [1, 1]
    assert pos[0, 7].tolist() == [1, 3] and pos[0, 8].tolist() == [2, 1]  # row-major (y, x)


def test_svd_orthogonalize() -> None:
    angle = 0.3
    R = torch.tensor([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1.0]])
    torch.testing.assert_close(svd_orthogonalize((2.0 * R).reshape(1, 9))[0], R.float(), atol=1e-6, rtol=0)
    M = torch.randn(16, 9, generator=torch.Generator().manual_seed(0))
    Rs = svd_orthogonalize(M)
    torch.testing.assert_close(torch.det(Rs), torch.ones(16), atol=1e-5, rtol=0)
