"""Goal labels: what episodes settled of an instruction's goal set, and where to send the next."""

from cerlla.parser.goals import ALL_GOALS, GoalLabels, destinations, disputed


def test_labels_keep_what_each_pick_settled_and_allow_only_goal_sets_that_fit_it():
    labels = GoalLabels()
    labels.add(3, True)
    labels.add(5, False)
    labels.add(-1, False)                                  # nothing picked up: nothing settled
    assert (labels.right, labels.wrong) == (1 << 3, 1 << 5)
    assert labels.unlabelled == ALL_GOALS & ~(1 << 3 | 1 << 5)
    assert labels.allows(1 << 3) and labels.allows(1 << 3 | 1 << 7)
    assert not labels.allows(1 << 7)                       # misses a goal seen rewarded
    assert not labels.allows(1 << 3 | 1 << 5)              # rewards a goal seen unrewarded
    labels.add(3, True)
    assert labels.right == 1 << 3                          # settled once, for good


def test_disputed_goals_are_the_unsettled_ones_a_rival_disagrees_on():
    labels = GoalLabels(right=0b0001, wrong=0b1000)
    best, rivals = 0b0011, [0b0111, 0b0001]
    assert disputed(best, rivals, labels) == 0b0110
    assert disputed(best, [], labels) == 0
    labels.add(1, True)
    assert disputed(best, rivals, labels) == 0b0100


def test_episodes_go_to_disputed_goals_then_play_the_best_then_settle_anything():
    labels = GoalLabels(right=0b0001)
    best, dispute = 0b0011, 0b0100
    rooms = [0b0101, 0b0011, 0b11000, 0b10001, 0b0000]
    assert destinations(rooms, best, dispute, labels) == [0b0100, 0, 0b11000, 0, 0]
    labels.add(3, False)
    assert destinations([0b11000, 0b1000], best, dispute, labels) == [0b10000, 0b1000]


def test_the_best_candidates_own_check_asks_only_for_the_episodes_it_still_needs():
    from cerlla.parser.goals import own_episodes_needed

    assert own_episodes_needed(5, 5, 0.96, least=8, most=8) == 3         # 3 more, all won: 8 of 8
    assert own_episodes_needed(8, 8, 0.96, least=8, most=8) == 0
    assert own_episodes_needed(7, 8, 0.96, least=8, most=100) == 17      # 24 of 25 is 96%
    assert own_episodes_needed(7, 8, 0.96, least=8, most=8) == 8         # at most a wave
    assert own_episodes_needed(7, 8, 1.0, least=8, most=8) == 8          # a loss never passes 100%
    for wins, played in ((0, 0), (3, 4), (10, 12), (47, 50)):
        k = own_episodes_needed(wins, played, 0.9, least=8, most=1000)
        assert played + k >= 8 and wins + k >= 0.9 * (played + k)
        assert k == 0 or played + k - 1 < 8 or wins + k - 1 < 0.9 * (played + k - 1)   # no fewer would do
