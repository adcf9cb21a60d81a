"""Serving logic of the policy service: features + states + text -> action chunk."""

from __future__ import annotations

from cbfocus.policy.policy import PolicyInputError
from cbfocus.policy.info import PolicyInfo
from services.common.model import load_policy
from services.common.protocol import ServiceError, check_array
from services.common.settings import StackSettings
from services.policy.protocol import PredictRequest, PredictResponse


class PolicyServing:
    def __init__(self, settings: StackSettings, policy=None) -> None:
        self.settings = settings
        self.policy = policy or load_policy(settings)
        self.info = self.policy.info()
        self.policy.text_encoder  # noqa: B018 - load the text encoder now, not on the first request

    def metadata(self) -> PolicyInfo:
        return self.info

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
                               texts_digest=self.info.texts_digest, timing_ms=chunk.timings_ms)
