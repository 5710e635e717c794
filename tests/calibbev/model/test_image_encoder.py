from __future__ import annotations

import pytest
import torch

from calibbev.errors import BadInputError
from calibbev.model.image_encoder import ImageEncoder, ResNet, load_torchvision_resnet, upsample_centres

_BN = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")


def torchvision_resnet_keys(depth: int) -> dict[str, tuple[int, ...]]:
    """The state-dict keys and shapes of ``torchvision.models.resnet{depth}()``, written out from its architecture
    rules (independently of the project's implementation)."""
    blocks = {18: (2, 2, 2, 2), 34: (3, 4, 6, 3), 50: (3, 4, 6, 3)}[depth]
    bottleneck = depth >= 50
    exp = 4 if bottleneck else 1
    keys: dict[str, tuple[int, ...]] = {"conv1.weight": (64, 3, 7, 7)}

    def bn(prefix: str, c: int) -> None:
        for s in _BN:
            keys[f"{prefix}.{s}"] = () if s == "num_batches_tracked" else (c,)

    bn("bn1", 64)
    cin = 64
    for li, n in enumerate(blocks):
        planes = 64 * 2**li
        for bi in range(n):
            p = f"layer{li + 1}.{bi}"
            if bottleneck:
                keys[f"{p}.conv1.weight"] = (planes, cin, 1, 1)
                bn(f"{p}.bn1", planes)
                keys[f"{p}.conv2.weight"] = (planes, planes, 3, 3)
                bn(f"{p}.bn2", planes)
                keys[f"{p}.conv3.weight"] = (planes * 4, planes, 1, 1)
                bn(f"{p}.bn3", planes * 4)
            else:
                keys[f"{p}.conv1.weight"] = (planes, cin, 3, 3)
                bn(f"{p}.bn1", planes)
                keys[f"{p}.conv2.weight"] = (planes, planes, 3, 3)
                bn(f"{p}.bn2", planes)
            if bi == 0 and (li > 0 or cin != planes * exp):
                keys[f"{p}.downsample.0.weight"] = (planes * exp, cin, 1, 1)
                bn(f"{p}.downsample.1", planes * exp)
            cin = planes * exp
    keys["fc.weight"] = (1000, 512 * exp)
    keys["fc.bias"] = (1000,)
    return keys


@pytest.mark.parametrize("depth", [18, 34, 50])
def test_parameter_names_match_torchvision(depth):
    model = ResNet(depth=depth, width=64, num_classes=1000)
    got = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    assert got == torchvision_resnet_keys(depth)


def test_load_torchvision_state_dict_into_truncated_trunk(tmp_path):
    keys = torchvision_resnet_keys(50)
    g = torch.Generator().manual_seed(0)
    state = {k: (torch.randn(s, generator=g) if s else torch.tensor(7)) for k, s in keys.items()}
    path = tmp_path / "resnet50.pth"
    torch.save(state, path)
    enc = ImageEncoder(depth=50, width=64, c_rgb=32, c_out=16)
    skipped = load_torchvision_resnet(enc.backbone, path)
    assert all(k.startswith(("layer4.", "fc.")) for k in skipped) and "fc.weight" in skipped
    torch.testing.assert_close(enc.backbone.layer3[5].conv3.weight, state["layer3.5.conv3.weight"])
    torch.testing.assert_close(enc.backbone.bn1.running_var, state["bn1.running_var"])


def test_load_rejects_wrong_width_and_missing_keys(tmp_path):
    state = ResNet(depth=18, width=64).state_dict()
    path = tmp_path / "r18.pth"
    torch.save(state, path)
    with pytest.raises(BadInputError, match="wrong shape"):
        load_torchvision_resnet(ResNet(depth=18, width=32), path)
    del state["layer1.0.conv1.weight"]
    torch.save(state, path)
    with pytest.raises(BadInputError, match="missing 1 keys"):
        load_torchvision_resnet(ResNet(depth=18, width=64), path)


def test_feature_centres_are_at_stride_times_index():
    # A single bright input pixel at (8j, 8i) must peak the stride-8 response map at cell (i, j): the convention the
    # lifting relies on (feature coordinate = pixel / stride).
    torch.manual_seed(0)
    net = ResNet(depth=18, width=8, num_stages=2).eval()
    with torch.no_grad():
        for m in net.modules():  # an averaging trunk: positive weights so the response is a blob around the pixel
            if isinstance(m, torch.nn.Conv2d):
                m.weight.fill_(1.0 / m.weight[0].numel())
    x = torch.zeros(1, 3, 128, 128)
    x[0, :, 64, 40] = 1.0
    c3 = net.forward_stages(x)[1][0].sum(0)
    i, j = divmod(int(c3.argmax()), c3.shape[1])
    assert (i, j) == (64 // 8, 40 // 8)


def test_upsample_centres_reads_coarse_map_at_half_index():
    coarse = torch.arange(5.0).view(1, 1, 1, 5).expand(1, 1, 3, 5).contiguous()  # value = column index
    fine = upsample_centres(coarse, (6, 10), factor=2)
    expected = torch.clamp(torch.arange(10.0) / 2, max=4.0)
    torch.testing.assert_close(fine[0, 0, 0], expected)


def test_image_encoder_shapes():
    enc = ImageEncoder(depth=18, width=16, c_rgb=24, c_out=8)
    f_rgb, f = enc(torch.rand(2, 3, 64, 96))
    assert f_rgb.shape == (2, 24, 8, 12) and f.shape == (2, 8, 8, 12)
