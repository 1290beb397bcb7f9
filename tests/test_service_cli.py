"""Every service's command line: a bad argument or configuration is one ``error:`` line naming
it, and exit code 2 (never restarted by the supervisor or systemd), before any session opens."""

from __future__ import annotations

import pytest

from services.curtain_planner.__main__ import main as planner_main
from services.plc_driver.__main__ import main as driver_main
from services.reconstructor.__main__ import main as recon_main
from services.stop_arbiter.__main__ import main as arbiter_main
from services.testbed_sim.__main__ import main as sim_main

CASES = [
    (arbiter_main, ["--mapping-tolerance-m", "-1"], "--mapping-tolerance-m -1.0: must be >= 0"),
    (arbiter_main, ["--id", "a/b"], "--id:"),
    (driver_main, ["--sensor", "plc-green"], "plc-green"),
    (driver_main, ["--sensor", "plc-blue", "--decimate", "0"], "--decimate 0: must be >= 1"),
    (driver_main, ["--sensor", "plc-blue", "--inject-fault", "melt@1"], "--inject-fault 'melt'"),
    (planner_main, ["--sensor", "plc-green"], "plc-green"),
    (recon_main, ["--max-missing", "-1"], "--max-missing -1: must be >= 0"),
    (sim_main, ["--scenario", "no-such-scenario"], "no-such-scenario"),
    (arbiter_main, ["--cell", "no-such-cell"], "no-such-cell"),
]


@pytest.mark.parametrize("main, argv, says", CASES, ids=[f"{m.__module__.split('.')[1]}:{' '.join(a)}" for m, a, _ in CASES])
def test_bad_input_is_one_error_line_and_exit_code_2(main, argv, says, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err and err[-1].startswith("error: ") and says in err[-1], err


@pytest.mark.parametrize("main, argv", [(arbiter_main, []), (driver_main, ["--sensor", "plc-blue"]), (planner_main, []), (recon_main, []), (sim_main, [])])
def test_a_zenoh_option_zenoh_would_refuse_is_a_usage_error(main, argv, capsys):
    assert main(argv + ["--connect", "not-an-endpoint"]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1].startswith("error: ")
