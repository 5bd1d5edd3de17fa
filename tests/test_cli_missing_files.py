"""Every command that reads a path answers a missing one with one ``roboeye: error:`` line naming it and
exit code 2, never a traceback: the path given on the command line, or one a CSV it names holds."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

import roboeye_cli.main as cli

ABSENT = "absent"  # every missing path's name starts with it
SERVER = "127.0.0.1:1"  # nothing listens: a command that reached the network would fail otherwise
CHEAP_BUILD = ["--embedder", "rootsift_vlad", "--text-reader", "none"]


def _queries_csv(folder: Path, image: str) -> Path:
    path = folder / f"queries-{image}.csv"
    path.write_text(f"query_id,item_id,image\nq1,a,{image}\n")
    return path


def _commands(t: Path) -> dict[str, list[str]]:
    """Command -> its arguments with one input path missing (and every path read before it present)."""
    queries = str(_queries_csv(t, "view.jpg"))  # read as a CSV; its view is never opened
    absent = str(t / f"{ABSENT}.csv")
    build = ["index", "build", "--out", str(t / "root"), *CHEAP_BUILD]
    return {
        "identify": ["identify", "--server", SERVER, str(t / f"{ABSENT}.jpg")],
        "index build --catalog": [*build, "--catalog", absent],
        "index build --item-text": [*build, "--catalog", queries, "--item-text", absent],
        "index build --train-queries": [*build, "--catalog", queries, "--train-queries", absent],
        "index add --bundle": ["index", "add", "--bundle", str(t / ABSENT), "--catalog", queries],
        "index remove --bundle": ["index", "remove", "--bundle", str(t / ABSENT), "--items", "a"],
        "gate train --queries": ["gate", "train", "--bundle", str(t), "--queries", absent],
        "gate train --bundle": ["gate", "train", "--bundle", str(t / ABSENT), "--queries", queries],
        "eval --queries": ["eval", "--bundle", str(t), "--queries", absent],
        "eval --bundle": ["eval", "--bundle", str(t / ABSENT), "--queries", queries],
        "eval --containers": ["eval", "--server", SERVER, "--queries", queries, "--containers", absent],
        "eval, a view the queries CSV names": [
            "eval", "--server", SERVER, "--queries", str(_queries_csv(t, f"{ABSENT}.jpg"))
        ],
        "bundle promote": ["bundle", "promote", str(t / ABSENT)],
        "bundle prune": ["bundle", "prune", str(t / ABSENT), "--keep", "2"],
        "serve rerank": ["serve", "rerank", "--bundle", str(t / ABSENT), "--port", "0"],
        "serve embed-gate": [
            "serve", "embed-gate", "--bundle", str(t / ABSENT), "--port", "0", "--reranker", SERVER
        ],
        "protocol": ["protocol", "coil100", "--datasets", str(t / ABSENT), "--out", str(t / "protocol")],
        "parity beit3": ["parity", "beit3", "--fixture", str(t / f"{ABSENT}.pt")],
        "parity vggt": ["parity", "vggt", "--fixture", str(t / f"{ABSENT}.pt")],
        "train embedder": ["train", "embedder", "--data-root", str(t / ABSENT)],
        "train matcher": [
            "train", "matcher", "--checkpoint", str(t / f"{ABSENT}.pt"), "--variant", "vggt_tiny",
            "--coil100", str(t / ABSENT), "--out", str(t / "matcher"),
        ],
    }  # fmt: skip


COMMANDS = list(_commands(Path("/")))


@pytest.mark.parametrize("command", COMMANDS)
def test_a_missing_input_is_one_error_line_and_exit_code_2(command, tmp_path, capsys, monkeypatch) -> None:
    monkeypatch.setattr("roboeye_cli.serve._limit_torch_threads", lambda count: None)
    threads = torch.get_num_threads()  # parity sets the count before it opens the fixture
    try:
        code = cli.main(_commands(tmp_path)[command])
    finally:
        torch.set_num_threads(threads)
    err = capsys.readouterr().err
    assert code == 2, err
    assert len(err.splitlines()) == 1 and err.startswith("roboeye: error: "), err
    assert ABSENT in err and "Traceback" not in err
