"""The segmenter's frames: real demonstrations restored into their training scene with every
variation on, labelled by the simulator's ids; the vocabulary is every name the benchmark binds."""

import numpy as np

from cbfocus.sim.segframes import SEG_SEED_BASE, benchmark_vocabulary, build, label_map
from cbfocus.training.segframes import FrameStore


def test_the_vocabulary_is_every_bound_name():
    vocab = benchmark_vocabulary()
    assert vocab == sorted(vocab) and len(vocab) == len(set(vocab))
    assert {"red cube", "blue cube", "bin", "apple", "banana", "yellow ellipse", "red tool", "push obstacle"} <= set(vocab)
    assert not {"ground", "table workspace", "gripper"} & set(vocab)


def test_label_map():
    seg = np.array([[0, 1, 2], [3, 3, 9]])
    labels = label_map(seg, {0: "ground", 1: "red_cube", 2: "distractor_0", 3: "Bin", 9: "panda_hand"}, ["bin", "red cube"])
    assert labels.tolist() == [[0, 2, 0], [1, 1, 0]]


def test_frames_of_the_training_scene_with_variation(segmenter_frames, tmp_path):
    store = FrameStore(segmenter_frames)
    rgb, depth, labels = store.load()
    assert rgb.shape == (6, 128, 128, 3) and depth.dtype == np.uint16 and labels.shape == (6, 128, 128)
    vocab = store.vocabulary
    assert vocab == benchmark_vocabulary()
    shown = {vocab[i - 1] for i in np.unique(labels) if i}
    assert shown <= {"blue cube", "bin"} and "bin" in shown          # only the skill's objects are labelled
    assert ((labels == vocab.index("bin") + 1).sum(axis=(1, 2)) > 50).all()   # the bin shows in every frame
    meta = store.frames
    assert {m["seed"] for m in meta} == {SEG_SEED_BASE, SEG_SEED_BASE + 1}    # seeds of their own, not the demos'
    assert all(m["env_id"] == "CBF-PutIntoBin-v1" and 0 <= m["distractors"] <= 6 for m in meta)
    assert all(isinstance(m["default_look"], bool) for m in meta)   # whether the reset kept the plain table
    assert len({m["step"] for m in meta}) > 1
    # the depth is the scene's (millimetres, the table about half a metre to a metre away)
    assert 300 < np.median(depth[depth > 0]) < 1500
    # resumable: nothing twice
    again = build(segmenter_frames.parent / "demos", segmenter_frames, per_skill=2, n_frames=3, workers=1,
                  skills=["put_into_bin"], progress=False)
    assert again["new_frames"] == 0 and again["frames"] == 6
