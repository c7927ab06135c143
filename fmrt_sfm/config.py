"""FMRT model configuration: one source of defaults, named presets, frozen objects.

Every preset is a function returning a *fresh* :class:`FMRTConfig`, so nobody can mutate a shared
default (kornia's and LoFTR's global-config bug). Configs are frozen dataclasses: assigning to a
field raises, and :func:`FMRTConfig.from_dict` rejects unknown keys, so a typo in a user override
fails loudly instead of being silently ignored.

The ``paper`` preset carries every number the paper states (Implementation Details):
C̄ = 256, C̃ = 128, ρ = 0.2, w = 5, L1 = 4, L2 = 2, β = 0.2, γ = 8. The ``cpu`` preset is the same
architecture, narrower, on a pretrained XFeat trunk; it is what the shipped weights use
(see docs/design.md and docs/training.md).
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field, fields, is_dataclass
from typing import Any, Dict, Tuple

def _part(part: str, default: Any) -> Any:
    """A field that belongs to the ``inference`` or ``training`` part of a config; unmarked fields
    are the architecture (they change the parameter set, so they decide whether weights fit)."""
    return field(default=default, metadata={"part": part})


def config_parts(cfg: Any) -> Dict[str, Dict[str, Any]]:
    """{"architecture": ..., "inference": ..., "training": ...}: a config's fields by part (nested
    configs contribute under their field name)."""
    out: Dict[str, Dict[str, Any]] = {"architecture": {}, "inference": {}, "training": {}}
    for f in fields(cfg):
        v = getattr(cfg, f.name)
        if is_dataclass(v):
            for part, d in config_parts(v).items():
                if d:
                    out[part][f.name] = d
        else:
            out[f.metadata.get("part", "architecture")][f.name] = v if not isinstance(v, tuple) else list(v)
    return out


POS_ENCODINGS = ("awpe", "sinusoidal", "mlp", "none")
ATTENTIONS = ("gpal", "linear")
PWL_MODES = ("channel", "token", "none")
BACKBONES = ("resnetfpn", "xfeat")


@dataclass(frozen=True)
class BackboneConfig:
    """CNN backbone producing coarse (1/8) and fine (1/2) maps."""

    type: str = "resnetfpn"  # "resnetfpn" (LoFTR ResNetFPN_8_2 shape) or "xfeat" (pretrained trunk + FPN neck)
    initial_dim: int = 128  # resnetfpn stem width
    block_dims: Tuple[int, int, int] = (128, 196, 256)  # resnetfpn stage widths (1/2, 1/4, 1/8)
    freeze: bool = _part("training", False)  # freeze the trunk (xfeat: everything but the trainable neck)
    fine_blocks: int = 0  # xfeat: residual full-3×3 blocks on C̃ at 1/2 after the neck (docs/design.md)

    def __post_init__(self):
        if self.type not in BACKBONES:
            raise ValueError(f"backbone.type must be one of {BACKBONES}, got {self.type!r}")
        if self.fine_blocks < 0 or (self.fine_blocks and self.type != "xfeat"):
            raise ValueError(f"backbone.fine_blocks must be ≥ 0 and is only used by the xfeat backbone, "
                             f"got {self.fine_blocks} with {self.type!r}")


@dataclass(frozen=True)
class TransformerConfig:
    """Reconciliatory Transformer (RecFormer) stack settings."""

    nhead: int = 8
    attention: str = "gpal"  # "gpal" (paper) or "linear" (ablation: plain LoFTR linear attention)
    pwl: str = "channel"  # PWL weights per token and channel, per token only, or "none" (ablation)
    dw_kernels: Tuple[int, int] = (3, 5)  # DW branch pair (paper ablation: (3,5) / (3,7) / (5,7))
    lpffn_dw: bool = True  # ablation "w/o DW convolution in LPFFN"
    lpffn_hidden: int = 0  # width of the LPFFN squeeze MLP's hidden layer; 0 = C (one hidden layer of C)

    def __post_init__(self):
        if self.attention not in ATTENTIONS:
            raise ValueError(f"transformer.attention must be one of {ATTENTIONS}, got {self.attention!r}")
        if self.pwl not in PWL_MODES:
            raise ValueError(f"transformer.pwl must be one of {PWL_MODES}, got {self.pwl!r}")
        if len(self.dw_kernels) != 2 or any(k % 2 == 0 for k in self.dw_kernels):
            raise ValueError(f"transformer.dw_kernels must be two odd sizes, got {self.dw_kernels!r}")


@dataclass(frozen=True)
class FMRTConfig:
    """All numbers of one FMRT network. ``name`` ties a config to its weight files."""

    name: str = "paper"
    d_coarse: int = 256  # C̄
    d_fine: int = 128  # C̃
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    pos_encoding: str = "awpe"  # "awpe" (paper), "sinusoidal" (LoFTR), "mlp" (SuperGlue), "none"
    awpe_hidden: Tuple[int, ...] = (32, 64, 128)  # Conv1d widths of each AWPE axis branch before C̄
    coarse: TransformerConfig = field(default_factory=TransformerConfig)
    fine: TransformerConfig = field(default_factory=TransformerConfig)
    l1: int = 4  # coarse repetitions of eq. 4's update (self A, self B, cross A←B, cross B←A): the paper's L1
    # fine repetitions of the same (self, cross) update inside the w×w windows. The paper's L2 = 2
    # counts RecFormer layers (one self, one cross: LoFTR's fine transformer), i.e. l2 = 1 (docs/design.md)
    l2: int = 1
    # Coarse Matches Block
    match_threshold: float = _part("inference", 0.2)  # ρ
    temperature: float = _part("inference", 0.1)  # dual-softmax temperature (LoFTR)
    border_rm: int = _part("inference", 2)  # coarse cells at the (valid-region) border that never match
    chunk_size: int = _part("inference", 1024)  # rows of the score matrix computed at once (memory cap)
    # Fine Matches Block
    use_fmb: bool = True  # ablation "w/o FMB"
    window: int = 5  # w
    fine_concat_coarse: bool = True  # merge the coarse descriptor into each fine window token (LoFTR)
    # Loss
    beta: float = _part("training", 0.2)  # β in L = L_c + β L_f (eq. 9)
    # γ: GT fine offsets larger than γ px (network resolution) are not supervised
    gamma: float = _part("training", 8.0)
    coarse_loss: str = _part("training", "bce")  # "bce" (eq. 9) or "focal" (LoFTR's released code)
    focal_alpha: float = _part("training", 0.25)
    focal_gamma: float = _part("training", 2.0)
    # weight of the epipolar-negative term of the coarse loss on pairs with a known relative pose
    # (sfm_labels): BCE on every cell pair farther than coarse_epipolar_px from each other's
    # epipolar lines, rows without labels included (0 = off; docs/design.md)
    coarse_epipolar_weight: float = _part("training", 0.0)
    coarse_epipolar_px: float = _part("training", 16.0)
    # weight (times β) of the fine stage's epipolar term: for fine samples without a GT offset whose
    # window the epipolar line crosses, the refined point's distance to that line (0 = off)
    fine_epipolar_weight: float = _part("training", 0.0)
    train_coarse_percent: float = _part("training", 0.3)  # share of fine samples drawn from predictions
    train_pad_num_gt_min: int = _part("training", 64)  # GT matches always fed to the fine stage in training

    def __post_init__(self):
        if self.pos_encoding not in POS_ENCODINGS:
            raise ValueError(f"pos_encoding must be one of {POS_ENCODINGS}, got {self.pos_encoding!r}")
        if self.d_coarse % 2 or self.d_fine % 2:
            raise ValueError("d_coarse and d_fine must be even (GPAL splits them into two halves)")
        for t, d in ((self.coarse, self.d_coarse), (self.fine, self.d_fine)):
            if (d // 2) % t.nhead:
                raise ValueError(f"nhead={t.nhead} must divide half the width {d // 2}")
        if self.window % 2 == 0:
            raise ValueError(f"window must be odd, got {self.window}")
        if self.backbone.type == "resnetfpn" and self.backbone.block_dims[2] != self.d_coarse:
            raise ValueError("resnetfpn: block_dims[2] must equal d_coarse")
        if self.coarse_loss not in ("bce", "focal"):
            raise ValueError(f"coarse_loss must be 'bce' or 'focal', got {self.coarse_loss!r}")
        if self.coarse_epipolar_weight < 0 or self.fine_epipolar_weight < 0:
            raise ValueError("coarse_epipolar_weight and fine_epipolar_weight must be ≥ 0 (0 = off)")
        if self.coarse_epipolar_px <= 0:
            raise ValueError(f"coarse_epipolar_px must be > 0, got {self.coarse_epipolar_px}")

    # -- (de)serialisation -------------------------------------------------------------------
    def to_dict(self) -> Dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> "FMRTConfig":
        return _from_dict(cls, d, "config")

    def replace(self, **overrides: Any) -> "FMRTConfig":
        """Return a copy with (possibly nested, dotted) overrides: ``replace(**{"coarse.pwl": "none"})``."""
        d = self.to_dict()
        for key, value in overrides.items():
            _set_dotted(d, key, value)
        return FMRTConfig.from_dict(d)

    def architecture_dict(self) -> Dict[str, Any]:
        """The fields that change the parameter set (used to compare a checkpoint with a config):
        the ``architecture`` part of :func:`config_parts`, without the preset's name."""
        d = config_parts(self)["architecture"]
        d.pop("name")
        return d

    @property
    def inference(self) -> Dict[str, Any]:
        """Settings that change the output of given weights but not their shape (ρ, τ, ...)."""
        return config_parts(self)["inference"]

    @property
    def training(self) -> Dict[str, Any]:
        """Loss and sampling settings (only training reads them)."""
        return config_parts(self)["training"]


def _set_dotted(d: Dict[str, Any], key: str, value: Any) -> None:
    parts = key.replace("__", ".").split(".")
    cur = d
    for p in parts[:-1]:
        if p not in cur or not isinstance(cur[p], dict):
            raise KeyError(f"unknown config key {key!r}")
        cur = cur[p]
    if parts[-1] not in cur:
        raise KeyError(f"unknown config key {key!r}")
    cur[parts[-1]] = value


def _from_dict(cls, d: Dict[str, Any], where: str):
    known = {f.name: f for f in fields(cls)}
    unknown = set(d) - set(known)
    if unknown:
        raise KeyError(f"unknown {where} keys: {sorted(unknown)}")
    kwargs = {}
    for name, value in d.items():
        f = known[name]
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if is_dataclass(default) and isinstance(value, dict):
            kwargs[name] = _from_dict(type(default), value, f"{where}.{name}")
        elif isinstance(default, tuple) and isinstance(value, (list, tuple)):
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    return cls(**kwargs)


# -- presets ---------------------------------------------------------------------------------
def paper() -> FMRTConfig:
    """Every number from the paper: ResNet-FPN (256 @1/8, 128 @1/2), L1 = 4, L2 = 2 (l2 = 1), w = 5, ρ = 0.2."""
    return FMRTConfig(name="paper")


def cpu() -> FMRTConfig:
    """Same blocks, sized for CPU training and inference here.

    Pretrained XFeat trunk (frozen) with a trainable FPN neck and two full-3×3 residual blocks at
    1/2, C̄ = 128, C̃ = 64, 4 heads, L1 = 4 and L2 = 2 as the paper, and fewer fine-stage training
    samples per batch (docs/training.md).
    """
    return FMRTConfig(
        name="cpu",
        d_coarse=128,
        d_fine=64,
        backbone=BackboneConfig(type="xfeat", freeze=True, fine_blocks=2),
        awpe_hidden=(32, 64),
        coarse=TransformerConfig(nhead=4),
        fine=TransformerConfig(nhead=4),
        train_coarse_percent=0.1,
        train_pad_num_gt_min=32,
    )


def tiny() -> FMRTConfig:
    """A very small network for unit tests (random weights, seconds on CPU)."""
    return FMRTConfig(
        name="tiny",
        d_coarse=32,
        d_fine=16,
        backbone=BackboneConfig(type="resnetfpn", initial_dim=16, block_dims=(16, 24, 32)),
        awpe_hidden=(8, 16),
        coarse=TransformerConfig(nhead=2),
        fine=TransformerConfig(nhead=2),
        l1=1,
        l2=1,
        train_pad_num_gt_min=8,
    )


PRESETS = {"paper": paper, "cpu": cpu, "tiny": tiny}

# Ablation rows of the paper's Tables VI–VIII, as overrides on any preset.
ABLATIONS: Dict[str, Dict[str, Any]] = {
    "full": {},
    "no_awpe": {"pos_encoding": "none"},
    "pe_sinusoidal": {"pos_encoding": "sinusoidal"},
    "pe_mlp": {"pos_encoding": "mlp"},
    "linear_attention": {"coarse.attention": "linear", "fine.attention": "linear"},
    "no_pwl": {"coarse.pwl": "none", "fine.pwl": "none"},
    "no_lpffn_dw": {"coarse.lpffn_dw": False, "fine.lpffn_dw": False},
    "no_fmb": {"use_fmb": False},
    "dw_3_7": {"coarse.dw_kernels": (3, 7), "fine.dw_kernels": (3, 7)},
    "dw_5_7": {"coarse.dw_kernels": (5, 7), "fine.dw_kernels": (5, 7)},
}


def get_config(name: str = "cpu", ablation: str = "full", **overrides: Any) -> FMRTConfig:
    """A fresh preset, optionally with one ablation row and dotted overrides applied."""
    if name not in PRESETS:
        raise KeyError(f"unknown FMRT preset {name!r}; choose one of {sorted(PRESETS)}")
    if ablation not in ABLATIONS:
        raise KeyError(f"unknown ablation {ablation!r}; choose one of {sorted(ABLATIONS)}")
    cfg = PRESETS[name]()
    merged = {**ABLATIONS[ablation], **overrides}
    return cfg.replace(**merged) if merged else cfg
