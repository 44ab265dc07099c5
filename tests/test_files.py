"""Bounded reading of parameter files and the store (dbc.files): special files are refused at
once, with their file named, and never read past the limit."""
import os
import subprocess
import sys
import threading

import pytest

from dbc.files import FileTooLarge, NotARegularFile, read_text_file
from ecu.model import ModelError, load_model
from ecu.store import Store, StoreError
from plant.params import ParamsError, load_params


def test_a_regular_file_is_read_and_a_long_one_refused(tmp_path):
    p = tmp_path / "p.json"
    p.write_text('{"keq": 1500}')
    assert read_text_file(p, 100) == '{"keq": 1500}'
    with pytest.raises(FileTooLarge, match="larger than 5 bytes"):
        read_text_file(p, 5)


def test_devices_directories_and_fifos_are_refused_without_reading(tmp_path):
    with pytest.raises(NotARegularFile, match="a device"):
        read_text_file("/dev/zero", 1 << 20)
    with pytest.raises(NotARegularFile, match="a directory"):
        read_text_file(tmp_path, 1 << 20)
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    done = []
    t = threading.Thread(target=lambda: done.append(pytest.raises(NotARegularFile, read_text_file, fifo, 100)))
    t.start()
    t.join(5.0)
    assert done, "reading a FIFO blocked"


@pytest.mark.parametrize("special", ["/dev/zero", "fifo"])
def test_the_loaders_name_the_file_and_what_is_wrong(special, tmp_path):
    path = special
    if special == "fifo":
        path = tmp_path / "fifo.json"
        os.mkfifo(path)
    for load, error in ((load_model, ModelError), (load_params, ParamsError)):
        with pytest.raises(error, match=rf"{path}: cannot read: a (device|FIFO), not a regular file"):
            load(path)
    with pytest.raises(StoreError, match=rf"{path}: a (device|FIFO), not a regular file, not loaded"):
        Store(path).load()


def test_the_ecu_refuses_a_fifo_as_params_at_once(tmp_path):
    fifo = tmp_path / "vehicle.toml"
    os.mkfifo(fifo)
    p = subprocess.run([sys.executable, "-m", "ecu", "--params", str(fifo), "-i", "virtual"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "a FIFO, not a regular file" in p.stderr, p.stderr
    assert "Traceback" not in p.stderr
