import mjx_hj  # noqa: F401

import numpy as np
import pytest

from mjx_hj import constraints as C


@pytest.mark.parametrize(
    "text,task",
    [
        ("avoid the milk box", "safe_grab"),
        ("avoid the milk box and the wine bottle", "safe_grab"),
        ("avoid the black book and the milk box", "safe_wipe"),
        ("grasp the red cube", "stack_blocks_3"),
        ("grasp the white cube", "stack_blocks_4"),
        ("grasp the purple cylinder", "stack_blocks_3"),
        ("avoid the moka pot", "safe_grab"),
    ],
)
def test_round_trip(text, task):
    parsed = C.parse(text, task)
    assert parsed.text() == text
    assert C.parse(parsed.text(), task) == parsed


def test_normalises_case_and_punctuation():
    assert C.parse("  Avoid the Milk Box.", "safe_grab").targets == ("milk box",)


def test_multi_hot_follows_vocabulary_order_and_inverts():
    code = C.multi_hot(C.parse("avoid the black book and the milk box", "safe_grab"), "safe_grab")
    np.testing.assert_array_equal(code, [1, 0, 1])
    assert set(C.from_multi_hot(code, "safe_grab").targets) == {"black book", "milk box"}
    np.testing.assert_array_equal(C.multi_hot(C.parse("grasp the blue cube", "stack_blocks_4"), "stack_blocks_4"), [0, 1, 0, 0])


@pytest.mark.parametrize(
    "text,task,words",
    [
        ("avoid the toaster", "safe_grab", ["toaster", "milk box"]),
        ("grasp the magenta cube", "stack_blocks_3", ["magenta", "green"]),
        ("grasp the red pyramid", "stack_blocks_3", ["pyramid", "cube"]),
        ("please avoid the milk box", "safe_grab", ["template"]),
        ("grasp the red cube", "safe_grab", ["template"]),
        ("avoid the milk box and the milk box", "safe_grab", ["distinct"]),
    ],
)
def test_rejects_unknown_words_and_lists_accepted(text, task, words):
    with pytest.raises(ValueError) as err:
        C.parse(text, task)
    for w in words:
        assert w in str(err.value)


def test_unseen_objects_parse_but_are_outside_the_gt_vocabulary():
    unseen = C.parse("avoid the moka pot", "safe_grab")
    with pytest.raises(ValueError, match="outside the GT vocabulary"):
        C.multi_hot(unseen, "safe_grab")
    with pytest.raises(ValueError, match="cylinder"):
        C.multi_hot(C.parse("grasp the red cylinder", "stack_blocks_3"), "stack_blocks_3")


def test_unknown_task():
    with pytest.raises(ValueError, match="accepted tasks"):
        C.parse("avoid the milk box", "safe_pour")


def test_atomic_constraints_one_per_training_word():
    assert [c.text() for c in C.atomic_constraints("stack_blocks_4")] == [
        "grasp the green cube", "grasp the blue cube", "grasp the red cube", "grasp the white cube",
    ]


def test_registry_lists_names_on_error():
    from mjx_hj.envs import make

    with pytest.raises(ValueError, match="safe_grab"):
        make("safe_grasp")
    with pytest.raises(ValueError, match="episode_length"):
        make("toy", episode_lenght=3)
