import os
import subprocess
import sys

import pytest

from unveiler.sim.native_output import silenced_native_output


@pytest.mark.sim
def test_importing_and_connecting_print_nothing():
    """pybullet's C banners ('pybullet build time', 'argv[0]=') stay out of every command's output."""
    code = "import unveiler.sim\nfrom unveiler.sim.world import World\nWorld().close()\nprint('done')"
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert run.stdout == "done\n"
    assert run.stderr == ""


def test_silencing_restores_both_descriptors_and_lets_errors_through(capfd):
    with pytest.raises(RuntimeError, match="still raised"):
        with silenced_native_output():
            os.write(1, b"hidden\n")  # what C code does: straight to the descriptors
            os.write(2, b"hidden too\n")
            raise RuntimeError("still raised")
    os.write(1, b"shown\n")
    os.write(2, b"shown too\n")
    out, err = capfd.readouterr()
    assert out == "shown\n" and err == "shown too\n"
