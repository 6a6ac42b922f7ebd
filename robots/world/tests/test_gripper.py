"""Unit tests of the mirrored hand: when a hand asked to close is ready to (still, and where the
arm says it is). The cloth itself is exercised by the workspace's tests/cell.rs and tests/world.rs."""

import unittest

import numpy as np

from agdo_world.physics import CAUGHT_UP_M, STILL_AFTER_S, Gripper

TOP_DOWN = [1.0, 0.0, 0.0, 0.0]


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


class ReadyToClose(unittest.TestCase):
    def setUp(self):
        self.clock = Clock()
        self.g = Gripper("left", [0.0, 0.3, 0.0], clock=self.clock)

    def test_a_hand_that_never_reported_has_reached_nothing(self):
        self.assertFalse(self.g.reached([0.5, 0.0, 0.1]))
        self.assertFalse(self.g.ready_to_close([0.5, 0.0, 0.1]))

    def test_a_still_mirror_where_the_arm_says_it_is_closes(self):
        self.g.report([0.5, 0.0, 0.1], TOP_DOWN, 0.08, False)
        self.clock.t += STILL_AFTER_S + 0.01
        self.assertTrue(self.g.ready_to_close())
        self.assertTrue(self.g.ready_to_close([0.5, 0.0, 0.1 + 0.5 * CAUGHT_UP_M]))

    def test_a_still_mirror_short_of_where_the_arm_says_it_is_waits(self):
        # The state samples of the last motion have not reached the world yet: the mirror
        # stands still where the arm was, and closing there would catch what the arm left.
        self.g.report([0.5, 0.0, 0.3], TOP_DOWN, 0.08, False)
        self.clock.t += 5.0
        self.assertTrue(self.g.still())
        self.assertFalse(self.g.ready_to_close([0.5, 0.0, 0.1]))
        self.assertFalse(self.g.ready_to_close([0.5, 0.0, 0.3 + 2 * CAUGHT_UP_M]))

    def test_a_mirror_still_following_its_path_waits(self):
        self.g.report([0.5, 0.0, 0.3], TOP_DOWN, 0.08, False)
        self.g.report([0.5, 0.0, 0.1], TOP_DOWN, 0.08, True)
        self.clock.t += 5.0
        self.assertTrue(self.g.reached([0.5, 0.0, 0.1]))
        self.assertFalse(self.g.ready_to_close([0.5, 0.0, 0.1]))
        self.g.path.clear()  # the world stepped along it
        self.assertTrue(self.g.ready_to_close([0.5, 0.0, 0.1]))
        np.testing.assert_allclose(self.g.latest[0], [0.5, 0.3, 0.1])


if __name__ == "__main__":
    unittest.main()
