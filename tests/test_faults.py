"""Every case of the fault catalogue (tests/faults.py), run as a real command in a subprocess:
the documented exit status and one-line message, no traceback, nothing lost."""

import pytest
from faults import CASES, misbehaving_server, run_case


@pytest.fixture(scope="module")
def server_url():
    with misbehaving_server() as url:
        yield url


def test_the_catalogue_holds_distinct_cases_and_a_fast_tier():
    assert len(CASES) >= 60 and len({case.id for case in CASES}) == len(CASES)
    assert 3 <= sum(case.fast for case in CASES) <= 8


@pytest.mark.parametrize("case", [pytest.param(case, id=case.id, marks=() if case.fast else pytest.mark.slow)
                                  for case in CASES])
def test_fault(case, tmp_path, request):
    url = request.getfixturevalue("server_url") if any("{URL}" in a for a in case.argv) else "http://unused"
    outcome = run_case(case, tmp_path, url)
    assert not outcome.problems, (f"{case.fault}: {'; '.join(outcome.problems)}\nexit {outcome.status}\n"
                                  f"stderr:\n{outcome.stderr[-3000:]}\nstdout:\n{outcome.stdout[-1000:]}")
