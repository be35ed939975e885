"""Perception encoder: shapes, silence, the fusion equation, and the call input (our extension)."""

from __future__ import annotations

import numpy as np
import torch

from ctm_mcp.ctm import CTMConfig, GateInputs, InputShapeError, LogSpectrogram, PerceptionEncoder, pack_rgbd


def test_modality_shapes_at_the_paper_sizes() -> None:
    cfg = CTMConfig()
    enc = PerceptionEncoder(cfg).eval()
    x = GateInputs.random(cfg, 2)
    with torch.no_grad():
        assert enc.vision(x.rgbd).shape == (2, 128)
        assert enc.audio(x.audio).shape == (2, 64)
        assert enc.proprio(x.proprio, x.tactile).shape == (2, 32)
        assert enc.call(x.call).shape == (2, 32)
        f = enc(x)
    assert f.shape == (2, 256) and float(f.abs().max()) <= 1.0


def test_stft_of_silence_is_finite(config) -> None:
    spec = LogSpectrogram(config)(torch.zeros(2, config.audio_samples))
    assert spec.shape == (2, config.stft_n_fft // 2 + 1, config.audio_samples // config.stft_hop + 1)
    assert torch.isfinite(spec).all()
    enc = PerceptionEncoder(config)
    x = GateInputs.random(config, 2)
    silent = GateInputs(x.rgbd, x.proprio, x.tactile, x.call, audio=None)
    f = enc(silent)
    assert torch.isfinite(f).all()
    loss = f.sum()
    loss.backward()  # and the gradients through the silent spectrogram are finite too
    assert all(torch.isfinite(p.grad).all() for p in enc.parameters() if p.grad is not None)
    zeros = GateInputs(x.rgbd, x.proprio, x.tactile, x.call, audio=torch.zeros(2, config.audio_samples))
    assert torch.allclose(enc(zeros), enc(silent))


def test_fusion_equation(config) -> None:
    enc = PerceptionEncoder(config)
    x = GateInputs.random(config, 1)
    parts = [enc.vision(x.rgbd), enc.audio(x.audio), enc.proprio(x.proprio, x.tactile), enc.call(x.call)]
    hand = torch.tanh(enc.fusion.linear.weight @ torch.cat(parts, -1)[0] + enc.fusion.linear.bias)
    assert torch.allclose(enc(x)[0], hand, atol=1e-6)


def test_call_input_matters_and_can_be_dropped(config, make_config) -> None:
    enc = PerceptionEncoder(config)
    x = GateInputs.random(config, 1)
    other = GateInputs(x.rgbd, x.proprio, x.tactile, x.call + 1.0, x.audio)
    assert not torch.allclose(enc(x), enc(other))
    paper = make_config(call_latent_dim=0)           # the paper's fusion, without the call
    enc0 = PerceptionEncoder(paper)
    assert enc0.fusion.linear.in_features == paper.vision_dim + paper.audio_dim + paper.proprio_latent_dim
    assert torch.allclose(enc0(x), enc0(other))


def test_the_fovea_pools_the_centre_of_the_view_apart(config, make_config) -> None:
    # With vision_pool="fovea" the camera's feature map is averaged over the whole map and over its central 4x4 and
    # 2x2 cells: a change at the target (the centre of the aimed view) weighs more than the same change at the edge,
    # where the global average alone cannot tell them apart.
    from ctm_mcp.ctm.encoders import pool_vision
    h = torch.zeros(1, 2, 8, 8)
    centre, edge = h.clone(), h.clone()
    centre[0, 0, 3, 4] = 1.0
    edge[0, 0, 0, 7] = 1.0
    assert torch.equal(pool_vision(centre, "mean"), pool_vision(edge, "mean"))
    pc, pe = pool_vision(centre, "fovea"), pool_vision(edge, "fovea")
    assert pc.shape == (1, 6)
    assert torch.allclose(pc[0], torch.tensor([1 / 64, 0.0, 1 / 16, 0.0, 1 / 4, 0.0]))
    assert torch.allclose(pe[0], torch.tensor([1 / 64, 0.0, 0.0, 0.0, 0.0, 0.0]))
    enc = PerceptionEncoder(make_config(vision_pool="fovea"))
    assert enc.vision.proj.in_features == 3 * 64
    assert enc.vision(GateInputs.random(config, 2).rgbd).shape == (2, config.vision_dim)


def test_the_zoom_shows_the_centre_of_the_view_at_twice_the_scale(config, make_config) -> None:
    # vision_zoom: the central half of the view, upsampled to the full size, goes through the same CNN beside the
    # view; what lies outside the central half cannot reach it.
    from ctm_mcp.ctm.encoders import zoom_view
    s = 16
    ramp = torch.arange(s, dtype=torch.float32).expand(1, 1, s, s).clone()    # column index
    z = zoom_view(ramp)
    assert z.shape == (1, 1, s, s)
    assert z.min() >= s // 4 - 0.5 and z.max() <= s - s // 4 - 0.5          # only columns 4..11 of 0..15
    assert torch.allclose(z[0, 0, 0, 1:] - z[0, 0, 0, :-1], torch.full((s - 1,), 0.5), atol=0.26)  # twice the scale
    zoomed = PerceptionEncoder(make_config(vision_pool="fovea", vision_zoom=True))
    assert zoomed.vision.proj.in_features == 2 * 3 * 64
    x = GateInputs.random(config, 2).rgbd
    assert zoomed.vision(x).shape == (2, config.vision_dim)
    outside = x.clone()
    outside[..., :, : s // 4 - 1] = 0.0                                        # change only the left quarter
    h = zoomed.vision.features(torch.cat([x, zoom_view(x)]) - 0.5)
    h2 = zoomed.vision.features(torch.cat([outside, zoom_view(outside)]) - 0.5)
    assert torch.equal(h[2:], h2[2:]) and not torch.equal(h[:2], h2[:2])


def test_the_microphone_branch_can_be_dropped(config, make_config) -> None:
    # audio_dim=0: no microphone branch (the simulation makes no sound, so it only ever saw a constant); a buffer
    # given anyway changes nothing.
    deaf = make_config(audio_dim=0)
    enc = PerceptionEncoder(deaf)
    assert enc.audio is None
    assert enc.fusion.linear.in_features == deaf.vision_dim + deaf.proprio_latent_dim + deaf.call_latent_dim
    x = GateInputs.random(config, 2)
    silent = GateInputs(x.rgbd, x.proprio, x.tactile, x.call, audio=None)
    assert enc(x).shape == (2, deaf.fused_dim) and torch.equal(enc(x), enc(silent))


def test_rgbd_packing_and_input_checks(config) -> None:
    rgb = np.full((16, 16, 3), 200, np.uint8)
    depth = np.full((16, 16), 2.0)
    depth[0, 0] = np.inf                               # no return: clipped to the far limit
    packed = pack_rgbd(rgb, depth)
    assert packed.shape == (4, 16, 16) and packed.dtype == np.uint8
    assert packed[3, 1, 1] == 128 and packed[3, 0, 0] == 255 and packed[0, 0, 0] == 200
    x = GateInputs.from_arrays(packed, np.zeros(6), np.zeros(4), np.zeros(8))
    assert x.rgbd.shape == (1, 4, 16, 16) and abs(float(x.rgbd[0, 0, 0, 0]) - 200 / 255) < 1e-6
    x.check(config)
    bad = GateInputs.from_arrays(packed, np.zeros(5), np.zeros(4), np.zeros(8))
    try:
        bad.check(config)
    except InputShapeError as exc:
        assert "proprio" in str(exc)
    else:
        raise AssertionError("a wrong proprio width must be refused")
