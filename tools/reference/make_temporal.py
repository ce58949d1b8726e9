#!/usr/bin/env python3
"""Generate the temporal-model reference fixtures (MobileNetV2 + LSTM) in tests/fixtures/.

The model is the PyTorch module a lab trains (ARCHITECTURES.md section 6):
`backbone` = timm MobileNetV2 (`num_classes=0`) applied to every frame, `lstm` =
`nn.LSTM(features, hidden, num_layers, batch_first=True)`, `fc` = `nn.Linear`; its
`state_dict()` is what `save_file` writes. To stay inside the fixture budget the
backbone is a committed fixture's weights (`mnv2_timm_w035_64x48_b2_f32`, `mvit_xxs_256_f16`;
timm names, the classifier dropped), so the case directory stores only `head.safetensors` (the `lstm.*`
and `fc.*` tensors, F16 values) and `io.safetensors`; the test joins the two under
`backbone.` exactly as `model.state_dict()` names them.

io.safetensors: `input` [N, T, 3, H, W] f32 (oldest frame first), `output_seq2one`
[N, classes], `output_seq2seq` [N, T, classes], `output_seq2one_prefix` [N, T, classes]
(step k: the seq2one model over frames 0..k, what a stream reports after frame k),
`act.features` [N, T, 1280] (the
backbone output per frame), `act.lstm` [N, T, hidden] (the last LSTM layer, every step).

Usage: make_temporal.py [--out DIR] (normally through tools/reference/regen.sh).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import torch  # noqa: E402
from torch import nn  # noqa: E402

import common  # noqa: E402
import mobilenetv2 as mv  # noqa: E402

FAMILY = "temporal"
CASES = [
    dict(name="tmp_mnv2_w035_lstm_48x40_t5_b2", arch="mobilenetv2_100_lstm",
         backbone_case="mnv2_timm_w035_64x48_b2_f32", n=2, t=5, hw=(48, 40), hidden=24, layers=2,
         classes=4, seed=3101, input_seed=3102,
         covers="MobileNetV2 (timm, width 0.35) + 2-layer LSTM (hidden 24) + fc over 5 frames of "
                "48x40, batch 2: frames folded into the batch, the LSTM over every step, "
                "seq2one (last step) and seq2seq (every step) heads from one state_dict"),
    dict(name="tmp_mvit_xxs_lstm_64_t5", arch="mobilevit_xxs_lstm", backbone_case="mvit_xxs_256_f16",
         n=1, t=5, hw=(64, 64), hidden=16, layers=1, classes=4, seed=3201, input_seed=3202,
         covers="MobileViT-XXS (timm) + LSTM (hidden 16) + fc over 5 frames of 64x64 ([0, 1] "
                "inputs), batch 1: the transformer backbone per frame under backbone."),
]


class TemporalLstm(nn.Module):
    def __init__(self, backbone: nn.Module, features: int, hidden: int, layers: int, classes: int):
        super().__init__()
        self.backbone = backbone
        self.lstm = nn.LSTM(features, hidden, num_layers=layers, batch_first=True)
        self.fc = nn.Linear(hidden, classes)

    def forward(self, x: torch.Tensor) -> dict:
        n, t = x.shape[:2]
        f = self.backbone(x.flatten(0, 1)).view(n, t, -1)
        y, _ = self.lstm(f)
        # What a seq2one stream reports after frame k: the model over frames 0..k.
        prefix = torch.stack([self.fc(self.lstm(f[:, : k + 1])[0][:, -1]) for k in range(t)], dim=1)
        return {"act.features": f, "act.lstm": y, "output_seq2one": self.fc(y[:, -1]),
                "output_seq2seq": self.fc(y), "output_seq2one_prefix": prefix}


def make_case(out: Path, c: dict) -> dict:
    common.setup_determinism()
    sd, _ = common.load_safetensors(out / c["backbone_case"] / "weights.safetensors")
    head_names = ("classifier.", "head.fc.")
    backbone_sd = {k: v.float() for k, v in sd.items() if not k.startswith(head_names)}
    if c["arch"] == "mobilevit_xxs_lstm":
        import timm

        backbone = timm.create_model("mobilevit_xxs", pretrained=False, num_classes=0)
    else:
        backbone = mv.build_timm(0.35, 0)
    backbone.load_state_dict(backbone_sd, strict=True)
    features = backbone.num_features
    torch.manual_seed(c["seed"])
    model = TemporalLstm(backbone, features, c["hidden"], c["layers"], c["classes"])
    g = common.generator(c["seed"])
    with torch.no_grad():
        # PyTorch's own LSTM init is U(-1/sqrt(H), 1/sqrt(H)); scaled up for the first layer
        # so the gates see the 1280 features with unit-ish pre-activations, biases spread.
        for name, p in model.lstm.named_parameters():
            bound = 1.0 / (features ** 0.5) * 2.0 if name.endswith("_l0") and "ih" in name else 0.4
            p.copy_((torch.rand(p.shape, generator=g) * 2 - 1) * bound)
        model.fc.weight.copy_(torch.randn(model.fc.weight.shape, generator=g) * 0.5)
        model.fc.bias.copy_(torch.randn(model.fc.bias.shape, generator=g) * 0.1)
    head = {k: v for k, v in model.state_dict().items() if k.startswith(("lstm.", "fc."))}
    stored, exact = common.round_state_dict(head, "F16")
    model.load_state_dict({**{f"backbone.{k}": v for k, v in backbone_sd.items()}, **exact}, strict=True)
    model.eval()
    n, t, (h, w) = c["n"], c["t"], c["hw"]
    make = common.make_images_zero_one if c["arch"] == "mobilevit_xxs_lstm" else common.make_images
    x = make(c["input_seed"], n * t, h, w).view(n, t, 3, h, w)
    with torch.no_grad():
        res = model(x)
    case_dir = out / c["name"]
    meta = {"arch": c["arch"], "classes": "LG,LG-IS,IS,IS-LG", "mode": "seq2one",
            "backbone": c["backbone_case"]}
    common.save_safetensors(case_dir / "head.safetensors", stored, meta)
    io = {"input": x.contiguous(), **{k: v.contiguous() for k, v in res.items()}}
    common.save_safetensors(case_dir / "io.safetensors", io)
    for k, v in res.items():
        print(f"  {k} {tuple(v.shape)} max|.| {v.abs().max():.4g}")
    print(f"{c['name']}: {common.dir_size(case_dir)} bytes")
    return dict(family=FAMILY, name=c["name"], covers=c["covers"], bytes=common.dir_size(case_dir))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=common.FIXTURES)
    args = ap.parse_args()
    common.check_versions(strict=True)
    cases = [make_case(args.out, c) for c in CASES]
    common.update_manifest(FAMILY, cases, manifest=args.out / "cases.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
