"""DUET's configs: the model's sizes (``ModelConfig``), training (``TrainConfig``) and the
agent's replay options (``DuetConfig``).

Two named model configs: ``reverie-base``, VLN-DUET's published REVERIE model (bert-base sizes,
9 language, 2 panorama and 4 cross-modal layers, 768-d ViT-B/16 view and object features, 4-d
angle features, graph spatial relations, dynamic fusion; ``map_nav_src/scripts/run_reverie.sh``
and ``models/vlnbert_init.py``), and ``small``, the same architecture shrunk so it trains on two
CPU cores in minutes on the fixture world. Both add the NOT-FOUND class of VLN-NF.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Literal

from harness.core.errors import HarnessError


@dataclass(frozen=True)
class ModelConfig:
    """Sizes of the dual-scale graph transformer (names follow VLN-DUET's BERT config).

    hidden_size, num_attention_heads, intermediate_size: every transformer layer's widths.
    num_l_layers: language (BERT) layers; num_pano_layers: panorama encoder layers;
    num_x_layers: cross-modal layers of each branch (local and global).
    vocab_size, max_position_embeddings, type_vocab_size: the BERT embeddings (bert-base-uncased
        WordPiece ids). max_action_steps: size of the map's step embedding.
    image_feat_size: per-view feature dimension; obj_feat_size: object feature dimension
        (0: no object tokens; equal to image_feat_size: objects share the view projection, as
        DUET does); angle_feat_size: sin/cos of heading and elevation (4, repeated if larger).
    graph_sprels: graph-distance-aware attention in the global branch. glocal_fuse: dynamic
        fusion of the two branches (else their average).
    hidden_dropout_prob, attention_probs_dropout_prob, feat_dropout: dropouts (``feat_dropout``
        on the input view and object features, DUET's ``drop_env``).
    not_found: add the NOT-FOUND class to the decision (VLN-NF).
    """

    hidden_size: int = 768
    num_attention_heads: int = 12
    intermediate_size: int = 3072
    num_l_layers: int = 9
    num_pano_layers: int = 2
    num_x_layers: int = 4
    vocab_size: int = 30522
    max_position_embeddings: int = 512
    type_vocab_size: int = 2
    max_action_steps: int = 100
    image_feat_size: int = 768
    obj_feat_size: int = 768
    angle_feat_size: int = 4
    graph_sprels: bool = True
    glocal_fuse: bool = True
    hidden_dropout_prob: float = 0.1
    attention_probs_dropout_prob: float = 0.1
    feat_dropout: float = 0.4
    layer_norm_eps: float = 1e-12
    initializer_range: float = 0.02
    not_found: bool = True

    def __post_init__(self) -> None:
        if self.hidden_size % self.num_attention_heads:
            raise HarnessError(f"hidden_size {self.hidden_size} is not a multiple of "
                               f"num_attention_heads {self.num_attention_heads}")
        if self.angle_feat_size % 4:
            raise HarnessError(f"angle_feat_size must be a multiple of 4, got "
                               f"{self.angle_feat_size}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict[str, Any]) -> ModelConfig:
        known = {f.name for f in fields(ModelConfig)}
        return ModelConfig(**{k: v for k, v in d.items() if k in known})


MODEL_CONFIGS: dict[str, ModelConfig] = {
    "reverie-base": ModelConfig(),
    # The same module tree at fixture scale; 128-d features are the sim backend's default.
    "small": ModelConfig(hidden_size=64, num_attention_heads=4, intermediate_size=128,
                         num_l_layers=2, num_pano_layers=1, num_x_layers=1,
                         max_position_embeddings=128, image_feat_size=128, obj_feat_size=128,
                         feat_dropout=0.1),
    # Smaller still, for the checkpoints shipped with the fixtures (fixtures/checkpoints/): the
    # word embeddings are most of a checkpoint's bytes, and they scale with the hidden size.
    "tiny": ModelConfig(hidden_size=16, num_attention_heads=2, intermediate_size=32,
                        num_l_layers=1, num_pano_layers=1, num_x_layers=1,
                        max_position_embeddings=128, image_feat_size=128, obj_feat_size=128,
                        feat_dropout=0.1),
}


def model_config(name: str, feature_dim: int = 0) -> ModelConfig:
    """The named model config; ``feature_dim`` > 0 sets the view (and object) feature size."""
    try:
        cfg = MODEL_CONFIGS[name]
    except KeyError:
        raise HarnessError(f"unknown DUET model config {name!r} (known: "
                           f"{', '.join(sorted(MODEL_CONFIGS))})") from None
    if feature_dim > 0:
        shared = cfg.obj_feat_size == cfg.image_feat_size
        cfg = replace(cfg, image_feat_size=feature_dim,
                      obj_feat_size=feature_dim if shared else cfg.obj_feat_size)
    return cfg


#: What the reference supervises: the whole reference walk (reach + exploration) ending in the
#: episode's FOUND / NOT-FOUND label (the DUET baseline), or only the reach prefix ending at
#: room entry with a STOP (ROAM's room navigator).
Targets = Literal["full", "reach"]


@dataclass(frozen=True)
class TrainConfig:
    """How DUET is trained (defaults follow ``run_reverie.sh`` where it applies).

    model: the model config's name. feature_dim: view/object feature size (0 = the model
        config's; must equal the perception cache's). backend: the perception backend whose
        features are read. max_objects: object tokens per viewpoint (DUET: 20).
    targets: ``full`` or ``reach`` (see ``Targets``).
    train_alg: ``imitation`` (teacher forcing only) or ``dagger`` (DUET's: a teacher-forced
        rollout weighted by ml_weight plus a rollout whose actions are sampled (``dagger_sample``)
        and supervised by the expert from wherever the agent got to).
    epochs, batch_size, lr, weight_decay, grad_clip: the optimiser (AdamW, DUET's adamW).
    max_action_len: decisions per episode (DUET: 15). max_instr_len: instruction tokens.
    seed: every random draw. threads: torch CPU threads (fixed for determinism).
    limit: train on the split's first N episodes (0 = all).
    val_split: the split models are selected on; val_limit: its first N episodes (0 = all).
    select: the metric (``harness.scoring.metrics`` field name) the selected checkpoint maximises.
    max_steps: the replay step budget used for validation (moves).
    exact_pose: the rollouts' pose after a move (see ``DuetConfig.exact_pose``); a model
        replays best under the pose it was trained with.
    exact_start: the rollouts' pose at the start (see ``DuetConfig.exact_start``).
    """

    model: str = "small"
    feature_dim: int = 0
    backend: str = "sim"
    max_objects: int = 20
    targets: Targets = "full"
    train_alg: Literal["imitation", "dagger"] = "imitation"
    ml_weight: float = 0.2
    dagger_sample: Literal["sample", "argmax"] = "sample"
    epochs: int = 20
    batch_size: int = 8
    lr: float = 5e-4
    weight_decay: float = 0.0
    grad_clip: float = 40.0
    max_action_len: int = 15
    max_instr_len: int = 200
    seed: int = 0
    threads: int = 1
    limit: int = 0
    val_split: str = "val_seen"
    val_limit: int = 0
    select: str = "rd_success"
    max_steps: int = 40
    exact_pose: bool = False
    exact_start: bool = False

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict[str, Any]) -> TrainConfig:
        known = {f.name for f in fields(TrainConfig)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise HarnessError(f"unknown DUET train config key(s): {', '.join(unknown)}")
        return TrainConfig(**d)


TRAIN_CONFIGS: dict[str, TrainConfig] = {
    "small": TrainConfig(),
    # DUET's REVERIE fine-tuning: DAgger with ml_weight 0.2, lr 1e-5, batch 8.
    "reverie-base": TrainConfig(model="reverie-base", train_alg="dagger", lr=1e-5,
                                epochs=50),
    # The recipe of the checkpoints shipped with the fixtures (``python -m fixtures.checkpoints``):
    # seconds on the small fixture world.
    "tiny": TrainConfig(model="tiny", epochs=3, limit=32, batch_size=4, val_limit=16),
}


def train_config(name: str, **overrides: Any) -> TrainConfig:
    try:
        base = TRAIN_CONFIGS[name]
    except KeyError:
        raise HarnessError(f"unknown DUET train config {name!r} (known: "
                           f"{', '.join(sorted(TRAIN_CONFIGS))})") from None
    return TrainConfig.from_dict({**base.to_dict(), **overrides})


@dataclass(frozen=True)
class DuetConfig:
    """The DUET agent's replay options (``harness replay --agent duet --set key=value``).

    train_config: which training config's selected checkpoint to find under the cache root
        (``<cache root>/checkpoints/duet/<train_config>-<hash>/selected.pt``) when
        ``checkpoint`` is not given. checkpoint: a checkpoint file (``harness train duet`` or
        ``harness duet import``).
    features: the perception backend the features must come from (checked against the
        observation's). feature_dim: the expected view feature size (0 = the checkpoint's).
    max_objects: object tokens per viewpoint. max_action_len: DUET decisions per episode
        (a move to a far map node is one decision and several steps).
    return_to_best: at a FOUND (STOP) decision, walk back to the visited node with the highest
        stop probability and ground there, as DUET's rollout does (when the step budget allows).
    threads: torch CPU threads.
    exact_pose: after a move, face the exact direction of the move at elevation 0 (this
        project's pose before issue 22). Off: VLN-DUET's pose, the centre of the view the new
        viewpoint was seen in (heading rounded to the view's 30-degree step, the view's
        elevation, -30, 0 or +30 degrees; ``features.view_pose``). Every angle and position
        feature is relative to the pose.
    exact_start: start at the episode's exact heading (this project's start before issue 22).
        Off: VLN-DUET's start, MatterSim's discretised heading, the nearest 30-degree step
        (``features.start_pose``).
    batch_size: episodes played in lockstep, as VLN-DUET's environment runs a batch (8, its
        ``run_reverie.sh``'s ``--batch_size``): each round one navigation pass over every
        episode that decides then (padded and masked; episodes that have ended drop out). 1:
        one episode at a time. The decisions are the same but for float rounding in the
        padded pass (``docs/scaling.md`` says what was measured); the batches are formed
        the same way whatever the workers or a resume.
    """

    train_config: str = "small"
    checkpoint: str | None = None
    features: str = "sim"
    feature_dim: int = 0
    max_objects: int = 20
    max_action_len: int = 15
    return_to_best: bool = True
    threads: int = 1
    exact_pose: bool = False
    exact_start: bool = False
    batch_size: int = 8
