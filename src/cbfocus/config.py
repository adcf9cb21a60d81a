"""Typed configuration of the method (pydantic models, one style everywhere).

Presets:

* ``paper``: the published configuration (DP3 PointNet without LayerNorm, GAT 128 -> 4x128
  -> 512, U-Net [256, 512, 1024], DDPM with 100 steps at inference), except that relation
  edges really reach the attention (``edge_dim``), which the published code omits.
* ``cpu`` (the default): the same graph encoder with LayerNorm (DP3's own default) and a role
  embedding, a U-Net of [64, 128, 256] that predicts the clean action chunk (DP3's choice), and
  DDIM with 1 step at inference, from t = 99 ("trailing" spacing; chosen in
  ``bench/denoiser_choice.py``: on held-out benchmark demonstrations 1 step has the lowest error of
  every row, and noise prediction is 20-30x worse at the same training budget).
* ``tiny``: a very small network for tests and quick experiments (the same diffusion settings as
  ``cpu``).
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator


class _Cfg(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class PointNetConfig(_Cfg):
    """DP3-style PointNet: per-point MLP, max-pool, projection."""

    in_channels: int = 3
    hidden_dims: tuple[int, ...] = (64, 128, 256)
    out_dim: int = 64
    use_layernorm: bool = True  # DP3's own default; the published Compose-by-Focus code turns it off
    final_norm: Literal["layernorm", "none"] = "layernorm"


class NodeConfig(_Cfg):
    """Node feature = [PointNet(points), MLP(robot state)] (+ role embedding, added)."""

    state_mlp_dims: tuple[int, ...] = (64, 64)
    role_embedding: bool = True


class GATConfig(_Cfg):
    """Two GAT layers: ``heads`` concatenated + ELU, then one head; mean pool.

    The paper's two ablations of the graph encoder are settings here, so that they train and
    serve on the same harness: ``encoder="concat"`` (no GNN: the node features concatenated in
    their slot order, the gripper first, then the sub-goal's objects, padded to ``max_nodes``,
    through a two-layer MLP of the same widths) and ``relations=False`` (no edges: the relation
    types never reach the attention, every pair of nodes is a plain context edge, as in the
    published code, whose edges are built but never given to its GAT)."""

    encoder: Literal["gat", "concat"] = "gat"
    relations: bool = True        # False: the "no edges" ablation
    hidden_dim: int = 128
    heads: int = 4
    out_dim: int = 512
    edge_dim: int = 32            # relation-type embedding size (edge features reach attention)
    negative_slope: float = 0.2
    context_edges: bool = True    # connect every node pair; pairs without relation get type "none"
    max_nodes: int = 8

    @model_validator(mode="after")
    def _check(self) -> "GATConfig":
        if not self.relations and not self.context_edges and self.encoder == "gat":
            raise ValueError("a GAT without relations needs context_edges: otherwise no node reads another")
        return self


class TextConfig(_Cfg):
    encoder: Literal["minilm", "open_clip"] = "minilm"
    embed_dim: int = 384          # 384 for MiniLM-L6, 512 for CLIP ViT-B/32
    proj_dims: tuple[int, ...] = (512, 512, 512)  # 3-layer MLP, as in the published code
    open_clip_model: str = "ViT-B-32"
    open_clip_checkpoint: str | None = None


class UNetConfig(_Cfg):
    down_dims: tuple[int, ...] = (64, 128, 256)
    kernel_size: int = 5
    n_groups: int = 8
    diffusion_step_embed_dim: int = Field(256, ge=4, multiple_of=2)   # sines and cosines: even
    cond_predict_scale: bool = True  # FiLM with scale and bias
    # the global condition's rank in the FiLM layers: None maps it straight into every block's FiLM
    # (Diffusion Policy); r first projects it linearly to r entries that every block shares, a
    # low-rank factor of the same map, cheaper to train (serving folds the two into one)
    cond_rank: int | None = Field(None, ge=1)

    @model_validator(mode="after")
    def _check(self) -> "UNetConfig":
        if any(d % self.n_groups for d in self.down_dims):
            raise ValueError(f"down_dims {self.down_dims} must be multiples of n_groups={self.n_groups}")
        return self


Sampler = Literal["ddpm", "ddim"]


class DiffusionConfig(_Cfg):
    num_train_timesteps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    clip_sample: bool = True
    # what the denoiser predicts: the noise (Diffusion Policy) or the clean action chunk (DP3)
    prediction_type: Literal["epsilon", "sample"] = "epsilon"
    sampler: Sampler = "ddim"        # default sampler at inference
    num_inference_steps: int = 8     # default step count at inference


class ReturnToStartConfig(_Cfg):
    """Between sub-goals, drive the arm back to the joint positions the episode began with
    before the next sub-goal starts: the demonstrations of every atomic skill begin there, and a
    composed skill otherwise begins wherever the previous one left the arm. The joint targets
    follow the straight line in joint space, the gripper holds the last target it was given."""

    enabled: bool = True
    max_joint_step: float = Field(0.03, gt=0)   # rad per control step, the joint that moves most
    tolerance: float = Field(0.05, gt=0)        # rad: arrived once every joint is this close
    max_steps: int = Field(96, ge=1)            # then the next sub-goal starts wherever the arm is
    # after a sub-goal that failed (a spent budget, a lost focus), open the hand on the way back: the
    # next skill's demonstrations begin with an open, empty hand, and one that still holds the
    # failed sub-goal's object cannot grasp the next; a sub-goal that held has let go already
    release_after_failure: bool = True
    open_gripper: float = 1.0                   # the gripper action that opens the hand (the Panda's)


class RetryConfig(_Cfg):
    """Beyond the paper: once every sub-goal of the plan has had its turn, try each one whose last
    attempt failed again, in the plan's order, each with its own step budget (and the return to the
    start pose before it); the scene's step limit ends the episode whenever it comes. The paper
    scores first attempts only, so this is off by default and reported apart."""

    enabled: bool = False
    attempts: int = Field(1, ge=1)   # further attempts of each failed sub-goal


class WorkspaceConfig(_Cfg):
    """The box, in world metres, that a ``points`` observation keeps of the whole scene (DP3's
    workspace crop): every camera's valid pixels inside it, the table's surface below ``lo``'s z
    left out, then farthest-point sampled to the policy's ``points_per_node``. The benchmark's
    table top is z = 0 and the robot's base stands at x = -0.615."""

    lo: tuple[float, float, float] = (-0.45, -0.5, 0.004)
    hi: tuple[float, float, float] = (0.45, 0.5, 0.6)

    @model_validator(mode="after")
    def _ordered(self):
        if not all(a < b for a, b in zip(self.lo, self.hi)):
            raise ValueError(f"workspace lo {self.lo} must lie below hi {self.hi} on every axis")
        return self


class PolicyConfig(_Cfg):
    # the policy type (cbfocus.policies): which network this config builds and which observation
    # the stack serves it; a checkpoint or training state from before types read as "scene_graph"
    type: str = Field("scene_graph", pattern=r"^[a-z][a-z0-9_]{0,63}$")
    preset: str = "cpu"
    state_dim: int = 9               # 7 arm joints + 2 finger joints
    action_dim: int = 8              # 7 joint targets + gripper
    horizon: int = 16                # predicted action-chunk length
    n_obs_steps: int = 2             # observation history T_o
    n_action_steps: int = 8          # executed actions per chunk
    # control steps between the frames of the observation history. Serving sees one frame per
    # action chunk, so the default (None) is ``n_action_steps``; training samples the same spacing
    obs_stride: int = Field(None, ge=1, validate_default=False)
    points_per_node: int = 100
    # serving: the width of a binomial filter run along each predicted chunk's joint targets
    # (every action dimension but the last, the gripper) before it is executed; 1 leaves the
    # chunk as sampled. Odd, so that a filtered action stays centred on its own step
    action_smoothing: int = Field(1, ge=1, le=15)
    # what the chunk's arm targets are: "absolute" joint positions, or "relative": offsets from the
    # joint positions of the newest observed frame (the first action_dim - 1 dimensions; the
    # gripper, the last, stays absolute); serving adds the current joints back
    action_space: Literal["absolute", "relative"] = "absolute"
    # with action_space "relative": the atomic skills whose chunks stay absolute joint positions
    # (a per-skill action space, told apart by the sub-goal text each skill was trained with; each
    # space has its own action normalizer)
    absolute_skills: tuple[str, ...] = ()
    pointnet: PointNetConfig = Field(default_factory=PointNetConfig)
    node: NodeConfig = Field(default_factory=NodeConfig)
    gat: GATConfig = Field(default_factory=GATConfig)
    text: TextConfig = Field(default_factory=TextConfig)
    unet: UNetConfig = Field(default_factory=UNetConfig)
    diffusion: DiffusionConfig = Field(default_factory=DiffusionConfig)
    # the crop of a "points" observation (a policy type served the whole scene's points: DP3)
    workspace: WorkspaceConfig = Field(default_factory=WorkspaceConfig)

    @model_validator(mode="before")
    @classmethod
    def _default_stride(cls, data):
        if isinstance(data, dict) and data.get("obs_stride") is None:
            data = {**data, "obs_stride": data.get("n_action_steps", 8)}
        return data

    @field_validator("absolute_skills")
    @classmethod
    def _sorted_skills(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        return tuple(sorted(v))   # a set of skills: one order, so two runs of the same set compare equal

    @model_validator(mode="after")
    def _check(self) -> "PolicyConfig":
        if self.action_space == "relative" and not 1 <= self.action_dim - 1 <= self.state_dim:
            raise ValueError(f"relative actions offset the first action_dim - 1 = {self.action_dim - 1} targets from "
                             f"as many joints of the robot state ({self.state_dim})")
        if self.absolute_skills and self.action_space != "relative":
            raise ValueError("absolute_skills keeps some skills' chunks absolute in a relative action space: "
                             "it needs action_space 'relative'")
        if len(set(self.absolute_skills)) != len(self.absolute_skills) or not all(
                isinstance(k, str) and k.strip() for k in self.absolute_skills):
            raise ValueError(f"absolute_skills must be distinct skill names, got {self.absolute_skills}")
        if self.action_smoothing % 2 == 0:
            raise ValueError(f"action_smoothing must be odd, got {self.action_smoothing}")
        if self.n_obs_steps - 1 + self.n_action_steps > self.horizon:
            raise ValueError("n_obs_steps - 1 + n_action_steps must not exceed horizon")
        if self.horizon % (2 ** (len(self.unet.down_dims) - 1)):
            raise ValueError(f"horizon {self.horizon} must be divisible by 2^(len(down_dims)-1)")
        return self

    def history_offsets(self) -> tuple[int, ...]:
        return history_offsets(self.n_obs_steps, self.obs_stride)

    @property
    def node_dim(self) -> int:
        return self.pointnet.out_dim + self.node.state_mlp_dims[-1]

    @property
    def obs_feature_dim(self) -> int:
        return self.gat.out_dim + self.state_dim + self.text.proj_dims[-1]

    @property
    def global_cond_dim(self) -> int:
        return self.obs_feature_dim * self.n_obs_steps


def history_offsets(n_obs_steps: int, obs_stride: int) -> tuple[int, ...]:
    """Step offsets of the observation history, oldest first, the current frame last
    (``(-obs_stride, 0)`` for two frames). The training sampler and the episode runner both
    take them from here."""
    return tuple(-(n_obs_steps - 1 - k) * obs_stride for k in range(n_obs_steps))


class TrainConfig(_Cfg):
    """Optimisation settings; the published values are the defaults."""

    lr: float = 1e-4
    weight_decay: float = 1e-6
    betas: tuple[float, float] = (0.95, 0.999)
    warmup_steps: int = 500
    ema_power: float = 0.75
    batch_size: int = 64
    num_steps: int = 10_000
    checkpoint_every: int = 1000
    log_every: int = 50
    seed: int = 0
    device: str = "auto"             # "auto": CUDA when present
    num_workers: int = 0
    # bf16 autocast of forward and loss (weights, optimizer and EMA stay fp32); "auto": on where the
    # hardware does bf16 matrix products (CUDA with bf16, or a CPU with oneDNN bf16: AVX512-BF16 / AMX)
    precision: Literal["auto", "bf16", "fp32"] = "auto"
    # the diffusion timestep of each training sample is drawn uniformly from [min_timestep,
    # num_train_timesteps - 1]; one DDIM step at serving denoises from the last only, so a
    # min_timestep near it trains what is served (0: the whole schedule, as Diffusion Policy)
    min_timestep: int = Field(0, ge=0)
    # draw each batch's sequences evenly over the store's skill texts (a text first, then one of its
    # sequences) instead of in proportion to their frames
    balance_skills: bool = False


class SegmenterConfig(_Cfg):
    """The text-prompted segmenter (:mod:`cbfocus.models.segmenter`): one RGB-D camera image and one
    object's name, as its text embedding, give that object's mask (Grounded-SAM's interface).

    The image is resized to ``image_size``; depth (metres) is divided by ``max_depth`` and clipped
    to [0, 1]. The encoder halves the resolution at every level (``channels``); the decoder's
    features feed a per-pixel MLP of ``head_hidden`` units whose weights the text gives, so one
    image pass serves every name asked for."""

    image_size: int = Field(128, ge=16, multiple_of=16)
    channels: tuple[int, ...] = (16, 32, 48, 64)
    groups: int = 8
    text_encoder: Literal["minilm", "open_clip"] = "minilm"   # the policy's own (TextConfig.encoder)
    text_dim: int = 384
    text_hidden: int = 128
    head_hidden: int = Field(16, ge=1)
    max_depth: float = Field(2.0, gt=0)
    threshold: float = Field(0.5, gt=0, lt=1)   # mask probability

    @model_validator(mode="after")
    def _check(self) -> "SegmenterConfig":
        if len(self.channels) < 2:
            raise ValueError("channels needs at least two levels")
        if any(c % self.groups for c in self.channels):
            raise ValueError(f"channels {self.channels} must be multiples of groups={self.groups}")
        if self.image_size % 2 ** len(self.channels):
            raise ValueError(f"image_size {self.image_size} must be divisible by 2**{len(self.channels)}")
        return self


class DiscoveryRule(_Cfg):
    """When the learned segmenter says a camera shows an object, for describing a scene to the
    planner: a mask (in the whole vocabulary's competition) of at least ``min_pixels`` whose
    pixels are on average at least ``min_probability`` sure. A false object can change the plan,
    so this is stricter than what a focused mask needs."""

    min_pixels: int = Field(4, ge=1)
    min_probability: float = Field(0.0, ge=0.0, lt=1.0)

    def keeps(self, pixels: int, probability: float) -> bool:
        return pixels >= self.min_pixels and probability >= self.min_probability


class SegmenterTrainConfig(_Cfg):
    """Optimisation of the segmenter (``python -m cbfocus.training.segmenter``)."""

    steps: int = Field(3000, ge=1)
    batch_size: int = Field(16, ge=1)      # frames a step
    # names asked a frame: the objects it shows, then absent ones; None: every name of the vocabulary
    # (each absent one a "no mask" target: a mask head costs little, the image pass is shared)
    prompts: int | None = Field(None, ge=1)
    # the chance a frame gets the objects of 1-3 other frames pasted in (copy-paste augmentation)
    copy_paste: float = Field(0.7, ge=0, le=1)
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    seed: int = 0
    val_fraction: float = Field(0.1, ge=0, lt=1)
    log_every: int = 50
    checkpoint_every: int = 500


def preset(name: str, **overrides) -> PolicyConfig:
    """A named preset, with top-level field overrides."""
    if name == "paper":
        cfg = PolicyConfig(
            preset="paper",
            pointnet=PointNetConfig(use_layernorm=False, final_norm="none"),
            node=NodeConfig(role_embedding=False),
            unet=UNetConfig(down_dims=(256, 512, 1024)),
            diffusion=DiffusionConfig(sampler="ddpm", num_inference_steps=100),
        )
    elif name == "cpu":
        cfg = PolicyConfig(preset="cpu", diffusion=DiffusionConfig(prediction_type="sample", num_inference_steps=1))
    elif name == "tiny":
        cfg = PolicyConfig(
            preset="tiny",
            points_per_node=32,
            pointnet=PointNetConfig(hidden_dims=(32, 64), out_dim=32),
            node=NodeConfig(state_mlp_dims=(32,)),
            gat=GATConfig(hidden_dim=32, heads=4, out_dim=64, edge_dim=16),
            text=TextConfig(proj_dims=(64, 64, 64)),
            unet=UNetConfig(down_dims=(32, 64), diffusion_step_embed_dim=32),
            diffusion=DiffusionConfig(prediction_type="sample", num_inference_steps=1),
        )
    else:
        raise ValueError(f"unknown preset {name!r}; choose paper, cpu or tiny")
    if overrides:
        d = cfg.model_copy(update=overrides).model_dump()
        if "n_action_steps" in overrides and "obs_stride" not in overrides:
            d["obs_stride"] = None  # follows the new chunk length
        cfg = PolicyConfig.model_validate(d)
    return cfg


PRESETS = ("paper", "cpu", "tiny")
