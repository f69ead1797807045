"""
Soak, short (issue 7: memory stays flat): ``scripts/soak.py`` for ``BITNAZA_SOAK_S`` seconds.

Both modes of the soak, from the source tree: bringup's single process and one process per
node as the README's ``ros2 run`` lines. Each asserts, per process, RSS growth under 5 MB
over the run (the unbounded PostureMonitor grew ~280 kB/s: 17 MB in a minute), exit code 0
and that the force loop ran (commands answered force samples); bringup's single process
also that no stop latched (an ERROR on /diagnostics, the legs disabled, a process that
ended). Late cycles are printed, not asserted: this machine's two cores are shared. The mock
is the graph's clock (sim time), so that a starved bringup process slows simulated time
rather than latching a stale-data stop.
``BITNAZA_SOAK_S`` (default 60) sets the measured time per mode; CI's 2 minutes in all.
"""
import json
import os
import subprocess
import sys
import warnings

TOP = os.path.abspath(os.path.join(os.path.dirname(__file__), '..'))
SOAK_S = float(os.environ.get('BITNAZA_SOAK_S', '60'))


def _soak(mode, domain, tmp_path):
    out = tmp_path / f'soak_{mode}.json'
    args = [sys.executable, os.path.join(TOP, 'scripts', 'soak.py'), '--mode', mode,
            '--duration-s', str(SOAK_S), '--warmup-s', '15', '--sample-s', '5',
            '--domain', str(domain), '--from-source', '--sim-time', '--json', str(out)]
    done = subprocess.run(args, capture_output=True, text=True, timeout=SOAK_S + 400)
    assert out.exists(), done.stdout[-4000:] + done.stderr[-4000:]
    with open(out, encoding='utf-8') as handle:
        (report,) = json.load(handle)
    return report, done.stdout


def _check_memory_and_loop(report, text, count):
    assert report['problems'] == [], text
    rows = report['processes']
    assert len(rows) == count, text
    for row in rows:
        assert row['rss_start_mb'] is not None and row['rss_end_mb'] is not None, text
        assert row['rss_growth_mb'] < 5.0, text
        assert row['exit_code'] == 0, text
    assert report['force_samples'] > 200 * SOAK_S, text
    commands = [row['commands'] for row in rows if 'commands' in row]
    assert commands and min(commands) > 100 * SOAK_S, text


def test_soak_single_process(ros_domain, tmp_path):
    report, text = _soak('single', ros_domain, tmp_path)
    _check_memory_and_loop(report, text, 1)
    assert report['stops'] == {}, text


def test_soak_one_process_per_node(ros_domain, tmp_path):
    # Memory and the loop only: with nine processes on two shared cores a process starved
    # for > 100 ms trips a stale-data stop, correctly (sim time slows the mock's clock only
    # when the mock itself starves). `make soak` checks the stops of this mode too.
    report, text = _soak('split', ros_domain, tmp_path)
    _check_memory_and_loop(report, text, 8)
    if report['stops']:
        warnings.warn(f"soak split: stops under load: {report['stops']}")
