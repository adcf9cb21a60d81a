"""The fault tests (marked ``fault``: Redis killed or restarted empty, a service killed or hanging,
a planner replica killed, a planner restarted while Redis is down, a replica behind the balancer)
run with every HTTP call they make counted, per scenario.

    python -m tests.faults          # make faults

Prints one row per scenario, then the counts last: ``faults: scenarios N survived S requests R
503 A other_5xx B hangs H episodes_lost L``. A 503 is the stack's "a dependency is down or busy,
retry" (expected while a process is down); any other 5xx is a defect; a hang is a client call
that timed out; an episode is lost when its scenario failed (the episode did not go on).
"""

from __future__ import annotations

import sys
from collections import Counter
from functools import wraps

import httpx
import pytest


class Tally:
    def __init__(self) -> None:
        self.rows: dict[str, Counter] = {}
        self.outcome: dict[str, str] = {}
        self.current: str | None = None

    def count(self, key: str) -> None:
        if self.current is not None:
            self.rows.setdefault(self.current, Counter())[key] += 1

    def wrap(self, send):
        tally = self

        @wraps(send)
        def counted(client, request, *a, **kw):
            tally.count("requests")
            try:
                r = send(client, request, *a, **kw)
            except httpx.TimeoutException:
                tally.count("hangs")
                raise
            if r.status_code == 503:
                tally.count("503")
            elif r.status_code >= 500:
                tally.count("other_5xx")
            return r
        return counted

    # ---- pytest hooks ---------------------------------------------------------------------
    def pytest_configure(self, config):
        self._send = httpx.Client.send
        httpx.Client.send = self.wrap(self._send)

    def pytest_unconfigure(self, config):
        httpx.Client.send = self._send

    def pytest_runtest_setup(self, item):
        self.current = item.nodeid
        self.rows.setdefault(item.nodeid, Counter())

    def pytest_runtest_teardown(self, item):
        self.current = None

    def pytest_runtest_logreport(self, report):
        if report.failed or (report.when == "call" and report.nodeid not in self.outcome):
            self.outcome[report.nodeid] = "failed" if report.failed else report.outcome


def main(argv=None) -> int:
    tally = Tally()
    code = pytest.main(["-q", "-m", "fault", "tests", *(argv or sys.argv[1:])], plugins=[tally])
    print("\n| scenario | outcome | requests | 503 | other 5xx | hangs |\n|---|---|---|---|---|---|")
    for nodeid, c in tally.rows.items():
        print(f"| {nodeid} | {tally.outcome.get(nodeid, 'skipped')} | {c['requests']} | {c['503']} | "
              f"{c['other_5xx']} | {c['hangs']} |")
    ran = [n for n in tally.rows if tally.outcome.get(n) in ("passed", "failed")]
    total = sum((tally.rows[n] for n in ran), Counter())
    lost = sum(tally.outcome[n] == "failed" for n in ran)
    print(f"faults: scenarios {len(ran)} survived {len(ran) - lost} requests {total['requests']} 503 {total['503']} "
          f"other_5xx {total['other_5xx']} hangs {total['hangs']} episodes_lost {lost}")
    return int(code)


if __name__ == "__main__":
    raise SystemExit(main())
