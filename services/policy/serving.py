"""Serving logic of the policy service: features + states + text -> action chunk."""

from __future__ import annotations

from cbfocus.policy.policy import PolicyInputError
from cbfocus.runner.stages import texts_digest
from services.common.model import load_policy
from services.common.protocol import ServiceError, check_array
from services.common.settings import StackSettings
from services.policy.protocol import Metadata, PredictRequest, PredictResponse


class PolicyServing:
    def __init__(self, settings: StackSettings, policy=None) -> None:
        self.settings = settings
        self.policy, self.fresh = policy or load_policy(settings)
        self.texts_digest = texts_digest(self.policy.skill_texts)   # answered with every chunk: computed once
        self.policy.text_encoder  # noqa: B018 - load the text encoder now, not on the first request

    def metadata(self) -> Metadata:
        c = self.policy.cfg
        return Metadata(checkpoint_id=self.policy.checkpoint_id, fresh=self.fresh, preset=c.preset,
                        backend=self.policy.backend.name, sampler=c.diffusion.sampler,
                        steps=c.diffusion.num_inference_steps, prediction_type=c.diffusion.prediction_type,
                        state_dim=c.state_dim, action_dim=c.action_dim,
                        graph_feature_dim=c.gat.out_dim, horizon=c.horizon, n_obs_steps=c.n_obs_steps,
                        n_action_steps=c.n_action_steps, obs_stride=c.obs_stride, max_nodes=c.gat.max_nodes,
                        points_per_node=c.points_per_node,
                        text_encoder=c.text.encoder, action_smoothing=c.action_smoothing,
                        skill_texts=self.policy.skill_texts)

    def predict(self, req: PredictRequest) -> PredictResponse:
        c = self.policy.cfg
        f = check_array(req.features, "features", dtypes=("float",), shape=(None, c.gat.out_dim), finite=True)
        s = check_array(req.states, "states", dtypes=("float",), shape=(len(f), c.state_dim), finite=True)
        if not 1 <= len(f) <= c.n_obs_steps:
            raise ServiceError(422, f"history length must be 1..{c.n_obs_steps}, got {len(f)}", "features")
        if req.steps is not None and req.steps > c.diffusion.num_train_timesteps:
            raise ServiceError(422, f"steps must be at most {c.diffusion.num_train_timesteps}", "steps")
        try:
            chunk = self.policy.predict_from_features(f, s, req.text, req.sampler, req.steps, req.seed)
        except PolicyInputError as exc:
            raise ServiceError(422, str(exc), None) from None
        return PredictResponse(actions=chunk.actions, executable=chunk.executable, sampler=chunk.sampler,
                               steps=chunk.steps, checkpoint_id=self.policy.checkpoint_id,
                               action_smoothing=c.action_smoothing,
                               texts_digest=self.texts_digest, timing_ms=chunk.timings_ms)
