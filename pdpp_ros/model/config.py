"""Typed configuration of the ParkDiffusion++ model and its two training stages.

Defaults are the paper's values where it gives them (T_p, T_f, dt through :class:`DataConfig`;
K_intent = 6, M = 6, K_scene = 6; AdamW, lr 1e-4, cosine schedule, 20 epochs per stage).
Where the paper is silent (widths, loss weights, R, the gate's initial values) the defaults
are this project's choices, sized so that the model trains and predicts fast on a CPU.
Every config round-trips through :mod:`pdpp_ros.config` (dicts and YAML), and a checkpoint
carries its :class:`ModelConfig`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from pdpp_ros.schema import DataConfig


@dataclass
class EncoderConfig:
    """Scene encoder (Sec. "Scene Encoding"): Conv1D + GRU per agent, Transformer over agents,
    type-aware affine modulation, two map streams with cross-attention."""

    hidden: int = 64  # d: width of agent, map and context features
    conv_kernel: int = 3  # temporal Conv1D kernel (odd, 'same' padding)
    agent_layers: int = 2  # Transformer encoder layers over agents
    map_layers: int = 1  # point-MLP layers of each map stream (PointNet-style, max over points)
    heads: int = 4  # attention heads (agent Transformer and map cross-attention)
    dropout: float = 0.0
    position_scale_m: float = 10.0  # positions are divided by this before entering the network
    speed_scale_mps: float = 5.0  # velocities (and accelerations, per second) likewise


@dataclass
class TokenizerConfig:
    """Stage 1 ego intention tokenizer: K_intent learned mode embeddings, MLP on [c; e_k]."""

    num_intents: int = 6  # K_intent
    mode_embed_dim: int = 32  # d_e
    hidden: int = 128  # width of f_mode


@dataclass
class PredictorConfig:
    """Stage 2 conditional joint predictor: token MLP + FiLM, exposure gate, M marginals per
    agent with per-mode features, beam search over the top-R marginals, scene selector."""

    token_dim: int = 64  # d_tau: width of the token embedding
    hidden: int = 128  # width of the conditioned agent feature and the marginal decoder
    interaction_layers: int = 1  # Transformer layers over the conditioned agents (per intention)
    num_modes: int = 6  # M marginals per agent
    mode_feature_dim: int = 32  # compact per-mode feature summed by the selector
    num_scenes: int = 6  # K_scene joint candidates
    beam_top_r: int = 3  # R: marginals per agent the beam search may choose from
    selector_hidden: int = 128
    # Exposure gate e_i = sigma(alpha [R_path - d_line]_+ + beta [R_end - |p_i - g_k|]_+);
    # all four are learnable, these are their initial values (metres, 1/metre).
    gate_alpha: float = 0.5
    gate_beta: float = 0.5
    gate_r_path_m: float = 4.0
    gate_r_end_m: float = 6.0


@dataclass
class ModelConfig:
    """Everything needed to rebuild a :class:`pdpp_ros.model.pdpp.PDPP` (carried by checkpoints).

    ``share_encoder``: when True, Stage 2 reuses the frozen Stage 1 encoder (one encoder, as
    cheap as possible); when False (default) Stage 2 trains its own copy of the encoder,
    initialised from Stage 1, so the frozen tokenizer keeps the features it was trained on
    while the joint predictor gets features trained for every agent.
    """

    data: DataConfig = field(default_factory=DataConfig)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    tokenizer: TokenizerConfig = field(default_factory=TokenizerConfig)
    predictor: PredictorConfig = field(default_factory=PredictorConfig)
    share_encoder: bool = False


@dataclass
class Stage1LossConfig:
    """Stage 1: WTA SmoothL1 on the endpoint nearest the truth, CE towards it, diversity hinge."""

    xy_weight: float = 1.0  # lambda_xy
    cls_weight: float = 1.0  # lambda_cls
    div_weight: float = 0.1  # lambda_div
    div_margin_m: float = 2.0  # pairs of endpoints closer than this are pushed apart
    smooth_l1_beta_m: float = 1.0


@dataclass
class Stage2LossConfig:
    """Stage 2 supervised loss L_SUP: per-agent WTA regression + mode CE, selector CE.

    ``raw_weight`` is lambda_raw of L_GT; the CKD terms (lambda_cons, lambda_kd, lambda_safe,
    p_cf) belong to the CKD extension (``pdpp_ros.train.ckd``), which adds them as hooks.
    """

    raw_weight: float = 1.0  # lambda_raw
    marginal_reg_weight: float = 1.0
    marginal_cls_weight: float = 1.0
    selector_weight: float = 1.0
    smooth_l1_beta_m: float = 1.0
    ego_weight: float = 1.0  # extra weight of the ego's marginal term (1 = same as the others)


@dataclass
class OptimConfig:
    """AdamW with a cosine schedule (the paper: lr 1e-4, 20 epochs per stage)."""

    lr: float = 1e-4
    weight_decay: float = 0.01
    epochs: int = 20
    batch_size: int = 64
    grad_clip: float = 5.0  # max gradient norm (0 disables)
    warmup_steps: int = 0  # linear warm-up before the cosine decay
    min_lr_ratio: float = 0.01  # the cosine decays to lr * min_lr_ratio


@dataclass
class TrainConfig:
    """One training run of one stage."""

    model: ModelConfig = field(default_factory=ModelConfig)
    stage1: Stage1LossConfig = field(default_factory=Stage1LossConfig)
    stage2: Stage2LossConfig = field(default_factory=Stage2LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    seed: int = 0
    val_batch_size: int = 128
    max_val_samples: int = 0  # 0: the whole validation set each epoch
