"""Train a policy on an episode store.

    python -m cbfocus.training --store data/skills.zarr --out runs/cpu --preset cpu [--steps N]
    torchrun --standalone --nproc_per_node 2 -m cbfocus.training --store ... --out ...   # DDP

Resumes from ``--out`` when a training state is there (``--fresh`` starts over). Under
``torchrun`` every process trains on its share of the same global ``--batch-size``.
"""

from __future__ import annotations

import argparse

from cbfocus.config import PRESETS, TrainConfig, preset
from cbfocus.models.text import make_text_encoder
from cbfocus.policies.registry import UnknownPolicyType, get_policy_type
from cbfocus.policy.checkpoint import CheckpointError
from cbfocus.training.dataset import EpisodeStore
from cbfocus.training.trainer import Trainer


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--preset", choices=PRESETS, default="cpu")
    ap.add_argument("--steps", type=int, default=TrainConfig().num_steps)
    ap.add_argument("--batch-size", type=int, default=TrainConfig().batch_size)
    ap.add_argument("--lr", type=float, default=TrainConfig().lr)
    ap.add_argument("--checkpoint-every", type=int, default=TrainConfig().checkpoint_every)
    ap.add_argument("--log-every", type=int, default=TrainConfig().log_every)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--precision", choices=["auto", "bf16", "fp32"], default=TrainConfig().precision)
    ap.add_argument("--warmup-steps", type=int, default=TrainConfig().warmup_steps)
    ap.add_argument("--min-timestep", type=int, default=TrainConfig().min_timestep,
                    help="draw the diffusion timesteps from here to the last (served) one (default: the whole schedule)")
    ap.add_argument("--balance-skills", action="store_true",
                    help="draw each batch evenly over the skills (default: in proportion to their frames)")
    ap.add_argument("--action-space", choices=["absolute", "relative"],
                    help="the chunk's arm targets as joint positions or as offsets from the current joints "
                         "(default: the --init-from policy's, else the preset's)")
    ap.add_argument("--absolute-skills", type=lambda v: [k.strip() for k in v.split(",") if k.strip()],
                    help="with --action-space relative: these atomic skills (comma-separated names) keep absolute "
                         "joint targets, each space with its own normalizer (default: the --init-from policy's, "
                         "else none; '' for none)")
    ap.add_argument("--cond-rank", type=int,
                    help="the U-Net's FiLM layers read the global condition through one shared linear map to "
                         "this many entries (default: the --init-from policy's, else the preset's: the full "
                         "condition)")
    ap.add_argument("--step-embed-dim", type=int, help="the diffusion step embedding's width, even (default: the "
                                                      "--init-from policy's, else the preset's)")
    ap.add_argument("--graph-encoder", choices=["gat", "concat"],
                    help="the graph encoder (default: the preset's GAT); concat: the no-GNN ablation, the node "
                         "features concatenated in their slot order")
    ap.add_argument("--no-relations", action="store_true",
                    help="the no-edges ablation: the relation types never reach the GAT (as in the published code)")
    ap.add_argument("--policy-type", help="the policy type to train (cbfocus.policies; default: scene_graph, or "
                                          "--init-from's type); another package's types come through CBF_POLICY_TYPES")
    ap.add_argument("--fresh", action="store_true", help="discard an existing training state in --out")
    ap.add_argument("--init-from", help="a policy checkpoint to start the weights from (fine-tuning); "
                                        "the optimizer, schedule and normalizer start anew")
    ap.add_argument("--freeze-encoder", action="store_true",
                    help="with --init-from: keep its graph encoder and state normalizer, train the text "
                         "projection and U-Net on graph features computed once per observed frame")
    ap.add_argument("--keep-normalizer", action="store_true",
                    help="with --init-from: keep its state and action normalizer instead of fitting them on "
                         "this store (for data whose range is wider, e.g. expert corrections)")
    ap.add_argument("--n-obs-steps", type=int, help="frames of observation history (default: the preset's); with "
                                                   "--init-from, at least that policy's")
    ap.add_argument("--stop-at", type=int, help="stop (and save) at this step of the --steps schedule; "
                                               "a later run with the same --steps resumes from it")
    args = ap.parse_args(argv)
    store = EpisodeStore(args.store)
    overrides = {} if args.n_obs_steps is None else {"n_obs_steps": args.n_obs_steps}
    init_cfg = None
    if args.init_from:   # a fine-tune keeps the targets and FiLM of the policy it starts from unless told otherwise
        from cbfocus.policy.checkpoint import load_checkpoint

        try:
            init_cfg = load_checkpoint(args.init_from).config
        except (CheckpointError, OSError) as exc:
            ap.error(str(exc))
    kind = args.policy_type or (init_cfg.type if init_cfg is not None else None)
    try:
        get_policy_type(kind or "scene_graph")   # also reads CBF_POLICY_TYPES: a malformed one is a usage error
    except UnknownPolicyType as exc:
        ap.error(str(exc))
    if kind is not None:
        if init_cfg is not None and init_cfg.type != kind:
            ap.error(f"--init-from is a {init_cfg.type!r} policy, not a {kind!r} one")
        overrides["type"] = kind
    if args.action_space is not None:
        overrides["action_space"] = args.action_space
    elif init_cfg is not None:
        overrides["action_space"] = init_cfg.action_space
    if args.absolute_skills is not None:
        overrides["absolute_skills"] = args.absolute_skills
    elif init_cfg is not None and overrides.get("action_space") == "relative":
        overrides["absolute_skills"] = list(init_cfg.absolute_skills)
    try:
        cfg = preset(args.preset, state_dim=store.state_dim, action_dim=store.action_dim,
                     points_per_node=store.points_per_node, **overrides)
    except ValueError as exc:   # a history the chunk cannot hold, absolute skills in an absolute space
        ap.error(str(exc))
    unet = {k: v for k, v in (("cond_rank", args.cond_rank), ("diffusion_step_embed_dim", args.step_embed_dim))
            if v is not None}
    if init_cfg is not None:
        unet = {"cond_rank": init_cfg.unet.cond_rank,
                "diffusion_step_embed_dim": init_cfg.unet.diffusion_step_embed_dim, **unet}
    if unet:
        try:
            cfg = cfg.model_copy(update={"unet": type(cfg.unet).model_validate({**cfg.unet.model_dump(), **unet})})
        except ValueError as exc:   # a rank below 1, say
            ap.error(str(exc))
    gat = {"max_nodes": max(store.max_nodes, cfg.gat.max_nodes)}
    if init_cfg is not None:   # a fine-tune keeps its network's graph encoder
        gat.update(encoder=init_cfg.gat.encoder, relations=init_cfg.gat.relations)
    if args.graph_encoder is not None:
        gat["encoder"] = args.graph_encoder
    if args.no_relations:
        gat["relations"] = False
    try:
        cfg = cfg.model_copy(update={"gat": type(cfg.gat).model_validate({**cfg.gat.model_dump(), **gat})})
    except ValueError as exc:
        ap.error(str(exc))
    obs = store.observation
    if obs["kind"] == "points":   # the crop the store's frames had, which serving repeats
        cfg = cfg.model_copy(update={"workspace": type(cfg.workspace)(lo=obs["lo"], hi=obs["hi"])})
    try:
        configured = get_policy_type(cfg.type).configured(cfg)   # the type's own settings (DP3: one node, no edges)
    except (UnknownPolicyType, ValueError) as exc:
        ap.error(str(exc))
    if (args.graph_encoder is not None and configured.gat.encoder != args.graph_encoder) or \
            (args.no_relations and configured.gat.relations):
        ap.error(f"a {cfg.type!r} policy sets its own graph encoder ({configured.gat.encoder}, relations "
                 f"{configured.gat.relations}): drop --graph-encoder / --no-relations")
    cfg = configured
    try:
        tc = TrainConfig(num_steps=args.steps, batch_size=args.batch_size, lr=args.lr,
                         checkpoint_every=args.checkpoint_every, seed=args.seed, device=args.device,
                         precision=args.precision, warmup_steps=args.warmup_steps, log_every=args.log_every,
                         min_timestep=args.min_timestep, balance_skills=args.balance_skills)
    except ValueError as exc:   # pydantic's ValidationError: a negative --min-timestep, say
        ap.error(str(exc))
    if args.stop_at is not None and args.stop_at < 1:
        ap.error("--stop-at must be at least 1")
    try:
        trainer = Trainer(store, cfg, tc, args.out, make_text_encoder(cfg.text), fresh=args.fresh,
                          init_from=args.init_from, freeze_encoder=args.freeze_encoder,
                          keep_normalizer=args.keep_normalizer)
    except (CheckpointError, ValueError) as exc:   # a missing or mismatched --init-from, a store that does not fit
        ap.error(str(exc))
    path = trainer.train(resume=True, stop_at=args.stop_at)
    print(f"checkpoint: {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
