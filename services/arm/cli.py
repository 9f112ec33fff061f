"""``poker-arm``: the arm service, and its command.

    poker-arm [serve] [--config FILE]              run the service
    poker-arm calibrate [--config FILE] [--out F]  the camera-to-base transform, measured on the
                                                   twin with marks at known points, stored in a config
    poker-arm calibrate --board [...]              and the camera model (intrinsics, hand-eye) from
                                                   photos of a ChArUco board at many arm poses, with
                                                   its residuals at the deal area and the rack
"""
from __future__ import annotations

import argparse
import sys

from services.core.cli import service_or_command

from .service import main as serve


def calibrate(argv) -> int:
    from services.core.config import load_config
    from services.core.errors import PokerError
    from .calibration import calibrate_board_on_twin, calibrate_on_twin, write_calibration

    parser = argparse.ArgumentParser(prog="poker-arm calibrate")
    parser.add_argument("--config", help="cell config (default: the simulated cell)")
    parser.add_argument("--out", help="config file to store [calibration] in (default: --config, else calibration.toml)")
    parser.add_argument("--board", action="store_true",
                        help="also the camera model from photos of a ChArUco board at several arm poses")
    args = parser.parse_args(argv)
    try:
        config = load_config(args.config)
        calibration, pixels, base = calibrate_on_twin(config)
        board = calibrate_board_on_twin(config) if args.board else None
    except PokerError as exc:
        print(f"poker-arm calibrate: {exc}", file=sys.stderr)
        return 2
    for (u, v), (x, y), (mx, my) in zip(pixels, base, calibration.to_base(pixels)):
        print(f"pixel ({u:7.1f}, {v:6.1f}) -> base ({x:7.1f}, {y:7.1f}) mm, fitted ({mx:7.1f}, {my:7.1f})")
    print(f"{calibration.points} points, residual {calibration.residual_mm:.2f} mm RMS, {calibration.max_residual_mm:.2f} mm max")
    if board is not None:
        b = board.board
        print(f"ChArUco board: {b.views} photos, reprojection {b.reprojection_px:.3f} px RMS; camera model residual "
              f"{b.residual_deal_mm:.2f} mm RMS at the deal area, {b.residual_rack_mm:.2f} mm RMS at the rack "
              f"(the config's nominal camera {board.nominal_deal_mm:.2f} / {board.nominal_rack_mm:.2f} mm; the "
              f"affine map on the rack's 13 slots {board.affine_rack_mm:.2f} mm)")
    path = write_calibration(args.out or args.config or "calibration.toml", calibration, board.board if board else None)
    print(f"stored in {path}")
    return 0


def main(argv=None) -> int:
    return service_or_command(argv, ("calibrate",), serve, lambda argv: calibrate(argv[1:]), __doc__)


if __name__ == "__main__":
    sys.exit(main())
