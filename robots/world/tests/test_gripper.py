"""Unit tests of the mirrored hand: when a hand asked to close is ready to (still, and where the
arm says it is), and how its pads share their hold among stacked layers. The cloth itself is
exercised by the workspace's tests/cell.rs and tests/world.rs."""

import unittest

import numpy as np

from agdo_world.physics import CAUGHT_UP_M, STILL_AFTER_S, ClothWorld, Gripper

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


class PinchedLayers(unittest.TestCase):
    """The pads squeeze every layer between them: the hold slots are shared out by layer."""

    def setUp(self):
        self.world = ClothWorld.__new__(ClothWorld)
        self.world.scene = {"cloth": {"material": {"thickness": 0.003}}}

    def test_a_stack_is_pinched_in_every_layer_even_where_one_lies_nearer_the_closing_line(self):
        # Vertices best first: the top layer's (4.5 mm) all nearer the closing line than the
        # layer under it (1.5 mm). Four slots: two of each layer, each layer's best first.
        order = np.array([10, 11, 12, 13, 20, 21])
        zs = np.array([0.0045, 0.0046, 0.0044, 0.0045, 0.0015, 0.0016])
        chosen = self.world._by_layers(order, zs, 4)
        self.assertEqual(sorted(chosen), [10, 11, 20, 21])
        self.assertEqual(self.world._layers(zs[[0, 1, 4, 5]]), 2)

    def test_one_layer_takes_the_best_vertices_in_order(self):
        order = np.array([3, 1, 2])
        self.assertEqual(self.world._by_layers(order, np.array([0.0015, 0.0016, 0.0014]), 2), [3, 1])
        self.assertEqual(self.world._by_layers(order, np.array([0.0015, 0.0016, 0.0014]), 8), [3, 1, 2])
