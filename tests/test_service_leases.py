"""The lease owner string (``host:pid:rest``) read one way by the executor's liveness check
and by the tests' and soak's ``stage_holders``: a Celery owner's rest is a task id with
colons of its own."""

from __future__ import annotations

import socket

from service.execution import holder_alive, owner_pid

HOST = socket.gethostname()


def test_the_pid_of_a_lease_owner_on_this_host():
    assert owner_pid(f"{HOST}:4242:0123456789ab") == 4242  # a stage process (owner_id)
    assert owner_pid(f"{HOST}:4242:moenerf:job-id:0:pretrain/expert0") == 4242  # a Celery task
    assert owner_pid(f"other-{HOST}:4242:0123456789ab") is None  # another host: not ours to check
    assert owner_pid(f"{HOST}:not-a-pid:x") is None


def test_holder_alive_is_unknown_on_another_host_and_false_for_a_gone_pid():
    assert holder_alive(f"other-{HOST}:1:x") is None
    assert holder_alive(f"{HOST}:{2**22 + 12345}:x") is False  # above the largest pid_max Linux allows (2^22): no such process
