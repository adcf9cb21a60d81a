"""Every scene of the benchmark builds, resets and renders offline, through ``gymnasium.make``;
composition scenes vary (distractors, colours, light, camera) under the seed and can be made
plain; a spent sub-skill budget moves on to the next sub-skill, or (the rule before) ends the episode."""

import gymnasium as gym
import numpy as np
import pytest

import cbfocus.sim.tasks  # noqa: F401  (registers the envs, prepares Vulkan)
from cbfocus.planner.skills import SKILLS
from cbfocus.sim.registry import COMPOSITIONS, TRAINING, env_class, scenes


def _visible(env, obs) -> set[str]:
    seg = obs["sensor_data"]["base_camera"]["segmentation"].cpu().numpy()
    ids = set(np.unique(seg).tolist())
    return {v.name for k, v in env.unwrapped.segmentation_id_map.items() if k in ids}


@pytest.mark.parametrize("env_id", [e for e, _, _ in scenes()])
def test_scene_builds_resets_and_renders(env_id):
    env = gym.make(env_id, obs_mode="rgb+depth+segmentation")
    try:
        obs, _ = env.reset(seed=0)
        cam = obs["sensor_data"]["base_camera"]
        assert cam["rgb"].shape == (1, 128, 128, 3) and cam["depth"].shape == (1, 128, 128, 1)
        assert float(cam["rgb"].float().std()) > 5              # a real rendering, not a blank frame
        assert {"intrinsic_cv", "extrinsic_cv"} <= set(obs["sensor_param"]["base_camera"])
        assert obs["agent"]["qpos"].shape == (1, 9)
        u = env.unwrapped
        want = {a.name for a in u.objects.values()}
        assert want <= _visible(env, obs)                     # every task object is in view
        ev = u.evaluate()
        assert float(ev["score"][0]) == 0.0 and not bool(ev["success"][0])
        for skill in u.episode_skills():
            assert set(u.bindings[skill].values()) <= set(u.objects)
            assert skill in ev
        obs, *_ = env.step(env.action_space.sample() * 0)      # joint-position control steps
    finally:
        env.close()


def test_training_scenes_are_plain_and_compositions_varied():
    assert set(TRAINING) <= set(SKILLS) and len(SKILLS) == 13
    for skill, env_id in TRAINING.items():
        cls = env_class(env_id)
        assert cls.skills == (skill,) and not cls.default_variation.active
        assert cls.family == SKILLS[skill].family
    for env_id, family in COMPOSITIONS.items():
        cls = env_class(env_id)
        assert cls.default_variation.active and cls.family == family and len(cls.skills) >= 2


def test_composition_variation_is_seeded_and_switchable():
    env_id = "CBF-SortByColor-v1"
    env = gym.make(env_id, obs_mode="rgb+depth+segmentation")
    plain = gym.make(env_id, obs_mode="rgb+depth+segmentation", variation={})
    try:
        a, _ = env.reset(seed=3)
        names_a = {d.name for d in env.unwrapped._distractors}
        b, _ = env.reset(seed=4)
        a2, _ = env.reset(seed=3)
        rgb = lambda o: o["sensor_data"]["base_camera"]["rgb"][0].numpy().astype(int)  # noqa: E731
        assert np.abs(rgb(a) - rgb(a2)).mean() < 1.0            # same seed, same scene
        assert np.abs(rgb(a) - rgb(b)).mean() > 5.0             # another seed, another look
        assert {d.name for d in env.unwrapped._distractors} == names_a and names_a
        p, _ = plain.reset(seed=3)
        assert plain.unwrapped._distractors == [] and not plain.unwrapped.variation.active
        assert not any(n.startswith("distractor") for n in _visible(plain, p))
    finally:
        env.close()
        plain.close()


def test_clutter_variation_brings_four_to_six_distractors_into_view():
    """``clutter`` (the evaluation's ``--variation clutter``): 4-6 distractors in every scene,
    composition or training, kept clear of the task's objects; ``plain`` has none."""
    from cbfocus.sim.tasks.base import SceneVariation

    counts = []
    for env_id in ("CBF-StackingGame-v1", "CBF-PutIntoBin-v1"):
        env = gym.make(env_id, obs_mode="state", variation=SceneVariation.named("clutter").model_dump())
        try:
            for seed in range(3):
                env.reset(seed=seed)
                u = env.unwrapped
                counts.append(len(u._distractors))
                for d in u._distractors:
                    for name, a in u.objects.items():
                        gap = float(np.linalg.norm((d.pose.p[0, :2] - a.pose.p[0, :2]).numpy()))
                        assert gap > u.keepout(name), (env_id, seed, d.name, name, gap)
        finally:
            env.close()
    assert min(counts) >= 4 and max(counts) <= 6, counts
    assert SceneVariation.named("plain") == SceneVariation() and SceneVariation.named("scene") is None
    with pytest.raises(ValueError, match="variation"):
        SceneVariation.named("busy")


def test_default_look_keeps_the_training_scenes_table_floor_and_light():
    """``default_look``: the chance that a reset with the colour and light parts on keeps the
    training scene's own look (what the segmenter's frames mix in, :data:`SEG_VARIATION`)."""
    from cbfocus.sim.segframes import SEG_VARIATION
    from cbfocus.sim.tasks.base import SceneVariation

    def frame(**variation):
        kw = {"variation": SceneVariation(**variation).model_dump()} if variation else {}
        env = gym.make("CBF-PutIntoBin-v1", obs_mode="rgb+depth+segmentation", **kw)
        try:
            obs, _ = env.reset(seed=3)
            return obs["sensor_data"]["base_camera"]["rgb"].cpu().numpy()[0].astype(np.int16), env.unwrapped._default_look
        finally:
            env.close()

    looks = dict(table_color=True, background_color=True, lighting=True)
    plain, _ = frame()
    kept, default = frame(**looks, default_look=1.0)
    varied, not_default = frame(**looks)
    assert default and not not_default
    assert np.abs(kept - plain).max() == 0            # the same table, floor and light as the plain scene
    assert np.abs(varied - plain).mean() > 10          # painted and lit apart
    assert 0 < SEG_VARIATION["default_look"] < 1
    with pytest.raises(ValueError, match="default_look"):   # a chance, refused outside 0-1
        SceneVariation(default_look=1.5)


def test_lookalike_distractors_are_benchmark_objects_labelled_by_their_own_names():
    """``lookalikes``: distractors that copy benchmark objects the scene lacks, each labelled by
    the simulator's ids under the name the segmenter is prompted with (the segmenter's frames)."""
    from cbfocus.perception.segment import normalize_name
    from cbfocus.sim.env import id_to_name
    from cbfocus.sim.segframes import SEG_VARIATION, benchmark_vocabulary, label_map
    from cbfocus.sim.tasks.base import SceneVariation
    from cbfocus.sim.tasks.lookalikes import lookalike_names

    vocabulary = benchmark_vocabulary()

    def distractors(**variation):
        env = gym.make("CBF-PlaceAppleOnEllipse-v1", obs_mode="rgb+depth+segmentation",
                       variation=SceneVariation(distractors=(6, 6), **variation).model_dump())
        try:
            obs, _ = env.reset(seed=1)
            u = env.unwrapped
            seg = obs["sensor_data"]["base_camera"]["segmentation"].cpu().numpy()[0, ..., 0]
            labels = label_map(seg, id_to_name(env), vocabulary)
            seen = {vocabulary[i - 1] for i in np.unique(labels) if i}
            return [normalize_name(d.name) for d in u._distractors], set(u.objects), seen
        finally:
            env.close()

    names, own, seen = distractors(lookalikes=1.0)
    assert len(names) == 6 and len(set(names)) == 6                 # no object twice
    assert set(names) <= set(lookalike_names()) and not set(names) & own
    assert len(set(names) & seen) >= 4                               # labelled by their names in the camera
    assert set(lookalike_names()) <= set(vocabulary) and "bin" not in lookalike_names()
    primitives, _, _ = distractors()
    assert primitives == [f"distractor {i}" for i in range(6)]      # off: random primitives, as before
    assert 0 < SEG_VARIATION["lookalikes"] < 1
    with pytest.raises(ValueError, match="lookalikes"):
        SceneVariation(lookalikes=-0.1)


def _idle(on_budget: str):
    """CubeOutAndIn with the arm held still from the reset: (steps run, terminated, last info, env
    budgets, episode limit, the sub-skills that spent their budget)."""
    from mani_skill.utils.registration import REGISTERED_ENVS

    env = gym.make("CBF-CubeOutAndIn-v1", obs_mode="state", variation={}, on_budget=on_budget)
    try:
        env.reset(seed=0)
        budgets = env.unwrapped.sub_skill_budgets()
        limit = REGISTERED_ENVS["CBF-CubeOutAndIn-v1"].max_episode_steps
        hold = env.unwrapped.agent.robot.get_qpos()[0, :8].clone()
        hold[-1] = 0.04
        t, terminated, truncated = 0, False, False
        while t < limit + 5:
            t += 1
            _, _, terminated, truncated, info = env.step(hold.numpy())
            if terminated or truncated:
                break
        return t, bool(terminated), bool(truncated), info, budgets, limit, env.unwrapped.budget_spent
    finally:
        env.close()


def test_old_rule_a_spent_budget_ends_the_episode():
    """``on_budget="end"``: the first sub-skill idles past its budget and the episode ends there,
    long before its own limit."""
    t, terminated, _, info, budgets, limit, _ = _idle("end")
    assert budgets == {s: SKILLS[s].step_budget for s in ("take_out_of_bin", "put_into_bin")}
    assert t == budgets["take_out_of_bin"] < limit and terminated and bool(info["fail"][0])
    assert float(info["score"][0]) == 0.0


def test_a_spent_budget_moves_on_to_the_next_sub_skill():
    """The default rule: a spent budget fails that sub-skill only; the next gets its own budget and
    the env never fails the episode (the planner ends it after its last sub-goal), so idling runs
    to the episode limit, which holds both budgets and the steps between them."""
    from cbfocus.sim.tasks.base import AFTER_LAST_SUB_SKILL, BETWEEN_SUB_SKILLS

    t, terminated, truncated, info, budgets, limit, spent = _idle("next")
    assert limit == sum(budgets.values()) + BETWEEN_SUB_SKILLS + AFTER_LAST_SUB_SKILL
    assert t == limit and truncated and not terminated and not bool(info["fail"][0])
    assert spent == ["take_out_of_bin", "put_into_bin"]
    assert float(info["score"][0]) == 0.0


def test_unknown_budget_rule_is_refused():
    with pytest.raises(ValueError, match="on_budget"):
        gym.make("CBF-CubeOutAndIn-v1", obs_mode="state", on_budget="retry")
