"""``plcsafe up`` rotates the service logs that grow past the stack's limit, in place, while the
service keeps writing to its open file."""

from __future__ import annotations

import textwrap

import pytest

from common.errors import ConfigError
from deploy.stack import Supervisor, rotate_log
from deploy.stackfile import load_stack


def test_rotation_keeps_the_writer_writing_and_drops_the_oldest(tmp_path):
    path = tmp_path / "svc.log"
    writer = open(path, "ab", buffering=0)  # what the service holds: O_APPEND
    for gen in range(5):
        writer.write(f"generation {gen}\n".encode() * 10)
        rotate_log(path, keep=3)
    writer.write(b"after\n")
    writer.close()
    assert path.read_bytes() == b"after\n"  # no hole of NULs: the append lands at the new end
    assert [(tmp_path / f"svc.log.{i}").read_text().splitlines()[0] for i in (1, 2, 3)] == ["generation 4", "generation 3", "generation 2"]
    assert not (tmp_path / "svc.log.4").exists()


def stack_file(tmp_path, extra: str = "") -> object:
    path = tmp_path / "stack.toml"
    path.write_text(textwrap.dedent(f"""
        [stack]
        name = "t"
        {extra}
        [hosts.here]
        [[services]]
        name = "chatty"
        host = "here"
        command = ["python", "-c", "pass"]
        zenoh_client = false
        """))
    return load_stack(path)


def test_the_supervisor_rotates_only_logs_past_the_stack_limit(tmp_path):
    stack = stack_file(tmp_path, "log_max_mb = 0.001\nlog_keep = 2")
    assert (stack.log_max_bytes, stack.log_keep) == (1048, 2)
    sup = Supervisor(stack, "here", tmp_path / "run")
    log = sup.logs_dir / "chatty.log"
    sup.logs_dir.mkdir(parents=True)
    log.write_bytes(b"x" * 1000)
    sup.rotate_logs()
    assert log.stat().st_size == 1000 and not (sup.logs_dir / "chatty.log.1").exists()  # under the limit
    log.write_bytes(b"y" * 2000)
    sup.rotate_logs()
    assert (sup.logs_dir / "chatty.log.1").read_bytes() == b"y" * 2000
    assert b"log rotated at 2000 bytes" in log.read_bytes()
    own = sup.logs_dir / "supervisor.log"  # the detached supervisor's stdout and stderr
    own.write_bytes(b"z" * 1100)
    sup.rotate_logs()
    assert (sup.logs_dir / "supervisor.log.1").read_bytes() == b"z" * 1100 and own.stat().st_size == 0


def test_the_defaults_and_a_bad_limit(tmp_path):
    stack = stack_file(tmp_path)
    assert (stack.log_max_bytes, stack.log_keep) == (64 << 20, 3)
    with pytest.raises(ConfigError, match="log_keep"):
        stack_file(tmp_path, "log_keep = 0")
