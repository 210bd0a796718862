"""A virtual test rig: play an excitation export on the physics model and log it like a rig would.

    harmonicff excite --plant friction --scale quick --export run/ --format zarr
    python examples/virtual_rig.py run/ --snr 30 --periods 4
    harmonicff import run/ && harmonicff spectra && ...

It is `python -m harmonicff.rig_process` (what `harmonicff acquire --rig virtual` runs): it reads the
exported periods and excitation.json, waits settle_s, logs `--periods` periods of u and y at `--rate`
(default: the export's; it need not divide the period), adds white noise to y at `--snr` dB, and writes
recording.json + recordings.zarr, then rig.json (the rig seconds it took), into the same folder. A real
rig's script does the same; `harmonicff acquire --rig command --rig-command 'your_rig {folder}'` runs it.
"""

import sys

from harmonicff.rig_process import main

if __name__ == "__main__":
    sys.exit(main())
