"""The episode runner: the policy sees its history at the training sampler's spacing, hidden
objects are carried by the episode's node memory, and its state survives a round trip
through msgpack (the planner keeps it in Redis)."""

import numpy as np
import pytest

from cbfocus import wire
from cbfocus.config import preset
from cbfocus.graph.builder import FocusError
from cbfocus.graph.scene_graph import Node, Role
from cbfocus.planner.completion import CompletionResult
from cbfocus.planner.decompose import make_sub_goal
from cbfocus.planner.plan import Plan
from cbfocus.runner import Encoded, EpisodeRunner, EpisodeState, Observation, PolicyInfo, new_episode
from cbfocus.training.dataset import SequenceSampler

CFG = preset("tiny", state_dim=1, action_dim=1)


class RecordingStages:
    """Stages over a scripted scene: the robot state is the step, the cube hides on request."""

    def __init__(self, cfg=CFG, hidden_at=(), skill_texts=None):
        self.cfg, self.hidden_at, self.seen, self.step = cfg, set(hidden_at), [], 0
        self.skill_texts, self.texts, self.scenes = skill_texts, [], []

    def info(self):
        return PolicyInfo.of(self.cfg, "test", self.skill_texts)

    def perceive(self, obs, objects, scene=None):
        self.scenes.append(scene)
        nodes = [Node("gripper", Role.GRIPPER, np.zeros((4, 3)))]
        for o in objects:
            hidden = o.name == "red cube" and int(obs.robot_state[0]) in self.hidden_at
            nodes.append(Node(o.name, o.role, np.zeros((0, 3)) if hidden else np.full((4, 3), obs.robot_state[0]),
                              mask_area=0 if hidden else 10))
        return nodes

    def relate(self, nodes, obs):
        return []

    def encode(self, graph):
        return Encoded(np.full(CFG.gat.out_dim, graph.robot_state[0], np.float32))

    def predict(self, features, states, text, options):
        self.seen.append(states[:, 0].astype(int).tolist())
        self.texts.append(text)
        return np.zeros((self.cfg.n_action_steps, self.cfg.action_dim), np.float32)

    def complete(self, ctx):
        return CompletionResult(False, False, "not yet", "test")


def one_skill_episode() -> EpisodeState:
    return new_episode("test", Plan(instruction="test", sub_goals=[make_sub_goal("put_into_bin", obj="red cube", bin="bin")]))


def serve(stages, steps, st=None):
    runner, st = EpisodeRunner(stages, decomposer=None), st or one_skill_episode()
    for t in steps:
        st = EpisodeState.model_validate(wire.unpackb(wire.packb(st.model_dump())))   # through Redis and back
        runner.act(st, t, Observation([], np.array([t], np.float32)))
    return st


def test_history_has_the_training_sampler_spacing():
    """Train as you serve: the frames the policy sees at each request are the frames the
    training sampler pairs at that step of an episode (offsets and padding at the start)."""
    n = CFG.n_action_steps
    stages = RecordingStages()
    serve(stages, range(0, 6 * n, n))                 # one request per chunk, as every client does
    L = 6 * n
    data = {"points": np.zeros((L, 1, 1, 3), np.float32), "node_mask": np.ones((L, 1), bool),
            "roles": np.zeros((L, 1), np.int8), "edge_bits": np.zeros((L, 1, 1), np.uint32),
            "state": np.arange(L, dtype=np.float32)[:, None], "action": np.zeros((L, 1), np.float32),
            "text_id": np.zeros(L, np.int32)}
    sampler = SequenceSampler.for_policy(data, np.array([L]), CFG)
    current = sampler.indices[:, CFG.n_obs_steps - 1]
    trained = {int(c): sampler.batch(np.array([i]))["state"][0, :, 0].astype(int).tolist()
               for i, c in enumerate(current)}
    served = {steps[-1]: steps for steps in stages.seen}
    assert served == {t: trained[t] for t in served}
    assert served[2 * n] == [n, 2 * n] and served[0] == [0, 0]   # one chunk apart; padded at the start


def test_history_spacing_mismatch_is_caught():
    """The comparison above fails when training pairs consecutive frames but serving sees one
    frame per chunk (the defect this guards against)."""
    n = CFG.n_action_steps
    stages = RecordingStages()
    serve(stages, range(0, 3 * n, n))
    consecutive = SequenceSampler({"state": np.arange(3 * n, dtype=np.float32)[:, None]}, np.array([3 * n]),
                                  CFG.horizon, CFG.n_obs_steps, CFG.n_action_steps)
    i = int(np.flatnonzero(consecutive.indices[:, CFG.n_obs_steps - 1] == 2 * n)[0])
    assert consecutive.obs_indices[i].tolist() != stages.seen[-1]


def test_hidden_object_carried_by_the_episode_memory():
    """A cube the camera loses keeps its last points, across requests stored as msgpack; one
    never seen is an error naming it."""
    n = CFG.n_action_steps
    stages = RecordingStages(hidden_at={n, 2 * n})
    st = serve(stages, [0, n, 2 * n])
    assert "red cube" in st.memory["objects"] and st.memory["objects"]["red cube"]["age"] == 2
    with pytest.raises(FocusError, match="red cube"):
        serve(RecordingStages(hidden_at={0}), [0])


def test_a_lost_object_fails_its_sub_goal_and_the_next_one_starts():
    """An object seen once and then out of view for longer than node memory carries it fails the
    sub-goal that needs it, as a spent budget does; the episode goes on with the next sub-goal."""
    from cbfocus.graph.builder import NodeMemory

    plan = Plan(instruction="test", sub_goals=[make_sub_goal("put_into_bin", obj="red cube", bin="bin"),
                                               make_sub_goal("put_into_bin", obj="blue cube", bin="bin")])
    age = NodeMemory().max_age
    stages = RecordingStages(hidden_at=range(1, age + 5))
    runner, st = EpisodeRunner(stages, decomposer=None), new_episode("test", plan)
    outs = [runner.act(st, t, Observation([], np.array([t], np.float32))) for t in range(age + 3)]
    lost = next(t for t, o in enumerate(outs) if o.sub_goal_done)
    assert lost == age + 1                                 # carried for max_age frames, then given up
    assert [r.success for r in st.results] == [False] and st.results[0].reason.startswith("focus lost")
    assert "red cube" in st.results[0].reason and not outs[lost].episode_done
    assert outs[lost].sub_goal_index == 1 and len(outs[lost].actions) == CFG.n_action_steps
    assert stages.texts[-1] == plan.sub_goals[1].text      # the policy now serves the next sub-goal
    assert stages.scenes[-1] == ["red cube", "bin", "blue cube"]   # perception is told the plan's objects


def test_memory_starts_from_the_planning_scene():
    """An object behind the arm when its sub-goal starts keeps the points the planning scene saw."""
    from cbfocus.graph.scene_graph import SceneGraph

    scene = SceneGraph([Node("red cube", Role.OBJECT, np.full((4, 3), 0.5), mask_area=9),
                        Node("bin", Role.OBJECT, np.ones((4, 3)), mask_area=30)])
    plan = one_skill_episode().plan
    st = serve(RecordingStages(hidden_at={0}), [0], new_episode("test", plan, scene=scene))
    assert st.memory["objects"]["red cube"]["age"] == 1
    assert np.allclose(SceneGraph.from_dict(st.start_graph).node("red cube").points, 0.5)


def test_policy_conditioned_on_the_skills_training_text():
    """A sub-goal binding other objects than the skill's demonstrations (the blue cube where
    the red one was trained) is conditioned on the skill's training text: the binding reaches
    the policy as the focus. A policy that records no texts gets the sub-goal's own."""
    trained = {"put_into_bin": "put the red cube into the bin"}
    plan = Plan(instruction="t", sub_goals=[make_sub_goal("put_into_bin", obj="blue cube", bin="bin")])
    assert plan.sub_goals[0].text == "put the blue cube into the bin"
    stages = RecordingStages(skill_texts=trained)
    serve(stages, [0, CFG.n_action_steps], new_episode("t", plan))
    assert stages.texts == [trained["put_into_bin"]] * 2
    assert stages.info().conditioning == "skill text"
    plain = RecordingStages()
    serve(plain, [0], new_episode("t", plan))
    assert plain.texts == ["put the blue cube into the bin"] and plain.info().conditioning == "sub-goal text"
    other = RecordingStages(skill_texts={"stack_cube": "stack the purple cube on the red cube"})
    serve(other, [0], new_episode("t", plan))
    assert other.texts == ["put the blue cube into the bin"]   # a skill the policy was not trained on


class TwoSubGoalStages(RecordingStages):
    """Three joints and a gripper; the policy moves every joint +0.1 a step, the gripper's target
    0.7 for the first half of the chunk and -0.5 after; the first sub-goal is done at step 16, the
    second never."""

    def __init__(self):
        super().__init__(cfg=preset("tiny", state_dim=4, action_dim=4))
        self.predicted_at = []

    def predict(self, features, states, text, options):
        self.predicted_at.append((self.step, text))
        self.seen.append(states.copy())
        q = states[-1, :3]
        chunk = np.empty((self.cfg.n_action_steps, 4), np.float32)
        chunk[:, :3] = q + 0.1 * np.arange(1, self.cfg.n_action_steps + 1)[:, None]
        chunk[:, 3] = np.where(np.arange(self.cfg.n_action_steps) < self.cfg.n_action_steps // 2, 0.7, -0.5)
        return chunk

    def encode(self, graph):
        return Encoded(np.zeros(self.cfg.gat.out_dim, np.float32))

    def complete(self, ctx):
        first = ctx.sub_goal.skill == "take_out_of_bin"
        return CompletionResult(first and self.step >= 16, first and self.step >= 16, "scripted", "test")


class FirstFailsStages(TwoSubGoalStages):
    """The first sub-goal ends at step 16 without holding (as on a spent budget)."""

    def complete(self, ctx):
        first = ctx.sub_goal.skill == "take_out_of_bin"
        return CompletionResult(first and self.step >= 16, False, "scripted", "test")


class RetriedStages(TwoSubGoalStages):
    """Each sub-goal ends 16 steps after it starts; the second holds, the first only from step
    ``first_holds_from`` of the episode on (never by default)."""

    def __init__(self, first_holds_from=10**9):
        super().__init__()
        self.first_holds_from = first_holds_from

    def complete(self, ctx):
        held = ctx.sub_goal.skill == "put_into_bin" or self.step >= self.first_holds_from
        return CompletionResult(ctx.steps >= 16, ctx.steps >= 16 and held, "scripted", "test")


def drive_two_sub_goals(config, steps=120, episode=None, execute=None, stages=None, retry=None):
    """A robot that reaches every target at once: its joints are the last executed action's
    (``execute``: the first K of each chunk, else all)."""
    from cbfocus.config import RetryConfig, ReturnToStartConfig

    stages = stages or TwoSubGoalStages()
    runner = EpisodeRunner(stages, None, ReturnToStartConfig(**config), RetryConfig(**(retry or {})))
    plan = Plan(instruction="test", sub_goals=[make_sub_goal("take_out_of_bin", obj="red cube", bin="bin"),
                                               make_sub_goal("put_into_bin", obj="blue cube", bin="bin")])
    st, state, outs, t = new_episode("test", plan, return_to_start=episode), np.array([0.2, -0.1, 0.3, 0.04], np.float32), [], 0
    while t < steps:
        stages.step = t
        st = EpisodeState.model_validate(wire.unpackb(wire.packb(st.model_dump())))   # through Redis and back
        out = runner.act(st, t, Observation([], state.copy()))
        outs.append((t, out, state.copy()))
        if out.episode_done:
            break
        ran = out.actions[:execute] if execute else out.actions
        state[:3] = ran[-1, :3]
        t += len(ran)
    return stages, st, outs


def test_the_arm_goes_back_to_the_start_pose_between_sub_goals():
    start = np.array([0.2, -0.1, 0.3])
    stages, st, outs = drive_two_sub_goals({"enabled": True})
    (first, _), (second, text), history = stages.predicted_at[0], stages.predicted_at[2], stages.seen[2]
    one, two = (g.text for g in st.plan.sub_goals)
    assert [p[1] for p in stages.predicted_at[:2]] == [one, one] and first == 0
    back = [(t, o) for t, o, _ in outs if t >= 16 and t < second]
    assert back and back[0][0] == 16 and back[0][1].sub_goal_done and back[0][1].graph is None
    assert all(o.sub_goal == two and not o.episode_done for _, o in back)
    targets = np.concatenate([o.actions for _, o in back])
    assert np.all(targets[:, 3] == np.float32(-0.5))                       # the gripper holds its last target
    assert np.abs(np.diff(targets[:, :3], axis=0)).max() <= 0.03 + 1e-6    # no joint faster than max_joint_step
    here = next(s for t, _, s in outs if t == second)
    assert np.abs(here[:3] - start).max() <= 0.05 and text == two
    assert st.results[0].end_step == 16 and st.start_step == second        # the sub-goal starts once the arm is back
    np.testing.assert_array_equal(history, [here, here])                   # its history starts there


def test_without_returning_the_next_sub_goal_starts_where_the_arm_is():
    from cbfocus.config import ReturnToStartConfig

    stages, st, outs = drive_two_sub_goals({"enabled": False})
    assert stages.predicted_at[2] == (16, st.plan.sub_goals[1].text) and st.start_step == 16
    stages, st, outs = drive_two_sub_goals({"enabled": True, "max_steps": 8, "max_joint_step": 0.001})
    assert stages.predicted_at[2][0] == 24 and st.start_step == 24          # gave up after max_steps
    assert ReturnToStartConfig().enabled                                   # the default
    stages, st, outs = drive_two_sub_goals({"enabled": True}, execute=4)    # half of each chunk executed
    back = [o for t, o, _ in outs if t >= 16 and o.graph is None and not o.episode_done]
    assert back and all(np.all(o.actions[:, 3] == np.float32(0.7)) for o in back)   # the last target it was given
    for config, episode, returned in (({"enabled": True}, False, False), ({"enabled": False}, True, True)):
        stages, st, _ = drive_two_sub_goals(config, episode=episode)            # the episode's own choice wins
        assert (stages.predicted_at[2][0] > 16) == returned


def test_the_hand_opens_on_the_way_back_after_a_failed_sub_goal_unless_turned_off():
    def gripper_on_the_way_back(config, stages):
        stages, st, outs = drive_two_sub_goals(config, stages=stages)
        back = [o for t, o, _ in outs if t >= 16 and o.graph is None and not o.episode_done]
        assert back and st.results[0].end_step == 16
        return st.results[0].success, {float(v) for o in back for v in o.actions[:, 3]}

    release = {"enabled": True}                                                            # the default
    assert gripper_on_the_way_back(release, FirstFailsStages()) == (False, {1.0})          # opened
    assert gripper_on_the_way_back({**release, "open_gripper": 0.9}, FirstFailsStages()) == (False, {np.float32(0.9)})
    held = {"enabled": True, "release_after_failure": False}
    assert gripper_on_the_way_back(held, FirstFailsStages()) == (False, {np.float32(-0.5)})  # held
    assert gripper_on_the_way_back(release, TwoSubGoalStages()) == (True, {np.float32(-0.5)})   # it held: as it was


def test_a_failed_sub_goal_is_tried_again_after_the_plans_last_only_when_asked():
    def results(stages, retry):
        stages, st, outs = drive_two_sub_goals({"enabled": True}, steps=400, stages=stages, retry=retry)
        assert st.done and outs[-1][1].episode_done
        return st, outs, [(r.index, r.success, r.attempt) for r in st.results]

    st, _, got = results(RetriedStages(first_holds_from=60), None)                  # off (the default)
    assert got == [(0, False, 0), (1, True, 0)] and st.score == 0.5
    st, outs, got = results(RetriedStages(first_holds_from=60), {"enabled": True})
    assert got == [(0, False, 0), (1, True, 0), (0, True, 1)] and st.score == 1.0   # the retry held
    second = st.results[1]
    again = [o for t, o, _ in outs if t > second.end_step and not o.episode_done]
    assert again and all(o.sub_goal_index == 0 and o.sub_goal == st.plan.sub_goals[0].text for o in again)
    assert st.results[2].start_step > second.end_step + 8                         # after the return to the start pose
    st, _, got = results(RetriedStages(), {"enabled": True})                       # it never holds: one more try
    assert got == [(0, False, 0), (1, True, 0), (0, False, 1)] and st.score == 0.5
    st, _, got = results(RetriedStages(), {"enabled": True, "attempts": 2})
    assert got == [(0, False, 0), (1, True, 0), (0, False, 1), (0, False, 2)]
