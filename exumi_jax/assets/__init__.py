"""Data files shipped with the package.

``9dtact/sensor_left``: one real 9DTact sensor calibration from the public exUMI release
(MIT licence, see ``9dtact/LICENSE``). The synthetic generator renders over its reference
frame and converts depth with its ``Pixel_to_Depth.npy``, so nothing is downloaded.
"""

from pathlib import Path

ASSETS = Path(__file__).resolve().parent
SENSOR_LEFT = ASSETS / "9dtact" / "sensor_left"
