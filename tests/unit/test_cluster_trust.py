"""What ``ddhcd sweep``/``robustness --scheduler`` takes from a cluster: only rows of
plain data for the points it sent (a worker's other answer is refused, named, without a
traceback), and a TLS cluster only with its three files."""

from __future__ import annotations

import concurrent.futures as cf

import pytest

from ddhcd_rt.cli.robustness import security
from ddhcd_rt.core.errors import ClusterError, UsageError
from ddhcd_rt.ops.robustness import check_row, run_points

POINT = {"case": "nominal", "duration_s": 1.0, "plant": {"cylinder": {"mass_kg": 2.0}}}
ROW = {"case": "nominal", "duration_s": 1.0, "worker_pid": 7, "stable": True,
       "rms_position_error_m": 1.1e-4}


class _Answers(cf.Executor):
    """An executor whose futures are already done with the given answers (no threads)."""

    def __init__(self, *answers):
        self.answers = list(answers)

    def submit(self, fn, /, *args, **kwargs):
        f: cf.Future = cf.Future()
        a = self.answers.pop(0)
        if isinstance(a, BaseException):
            f.set_exception(a)
        else:
            f.set_result(a)
        return f


class _Payload:
    def __reduce__(self):  # what a hostile worker's pickled answer looks like
        return (print, ("pwned",))


def test_a_row_of_plain_data_for_its_point_is_taken():
    assert check_row(POINT, dict(ROW)) == ROW
    assert run_points([POINT], executor=_Answers(dict(ROW))) == [ROW]


@pytest.mark.parametrize(("answer", "words"), [
    (_Payload(), "a _Payload"),
    ("rows", "a str"),
    (dict(ROW, extra=_Payload()), "'extra' is not plain data"),
    ({k: v for k, v in ROW.items() if k != "stable"}, "without a 'stable' flag"),
    (dict(ROW, stable="yes"), "without a 'stable' flag"),
    (dict(ROW, case="heavy"), "another point"),
])
def test_anything_else_from_a_worker_is_refused_by_name(answer, words):
    with pytest.raises(ClusterError, match=words):
        run_points([POINT], executor=_Answers(answer))


def test_a_worker_that_failed_is_one_line():
    with pytest.raises(ClusterError, match="failed on its worker: AttributeError: boom"):
        run_points([POINT], executor=_Answers(AttributeError("boom")))


def test_tls_needs_its_three_files_and_only_on_tls(tmp_path):
    assert security("tcp://127.0.0.1:8786", None, None, None) is None
    with pytest.raises(UsageError, match="--tls-cert, --tls-key"):
        security("tls://127.0.0.1:8786", "ca.pem", None, None)
    with pytest.raises(UsageError, match="must be tls://"):
        security("tcp://127.0.0.1:8786", "ca.pem", "c.pem", "k.pem")
    with pytest.raises(UsageError, match="no such file"):
        security("tls://127.0.0.1:8786", str(tmp_path / "ca.pem"), str(tmp_path / "c"),
                 str(tmp_path / "k"))
