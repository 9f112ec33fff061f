"""``poker-arm``: the arm service, and its command.

    poker-arm [serve] [--config FILE]              run the service
    poker-arm calibrate [--config FILE] [--out F]  the camera-to-base transform, measured on the
                                                   twin with marks at known points, stored in a config
"""
from __future__ import annotations

import argparse
import sys

from services.core.cli import service_or_command

from .service import main as serve


def calibrate(argv) -> int:
    from services.core.config import load_config
    from services.core.errors import PokerError
    from .calibration import calibrate_on_twin, write_calibration

    parser = argparse.ArgumentParser(prog="poker-arm calibrate")
    parser.add_argument("--config", help="cell config (default: the simulated cell)")
    parser.add_argument("--out", help="config file to store [calibration] in (default: --config, else calibration.toml)")
    args = parser.parse_args(argv)
    try:
        calibration, pixels, base = calibrate_on_twin(load_config(args.config))
    except PokerError as exc:
        print(f"poker-arm calibrate: {exc}", file=sys.stderr)
        return 2
    for (u, v), (x, y), (mx, my) in zip(pixels, base, calibration.to_base(pixels)):
        print(f"pixel ({u:7.1f}, {v:6.1f}) -> base ({x:7.1f}, {y:7.1f}) mm, fitted ({mx:7.1f}, {my:7.1f})")
    print(f"{calibration.points} points, residual {calibration.residual_mm:.2f} mm RMS, {calibration.max_residual_mm:.2f} mm max")
    path = write_calibration(args.out or args.config or "calibration.toml", calibration)
    print(f"stored in {path}")
    return 0


def main(argv=None) -> int:
    return service_or_command(argv, ("calibrate",), serve, lambda argv: calibrate(argv[1:]), __doc__)


if __name__ == "__main__":
    sys.exit(main())
