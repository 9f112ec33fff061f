"""``poker-arm``: the arm service, and its command.

    poker-arm [serve] [--config FILE]              run the service
    poker-arm calibrate [--config FILE] [--out F]  the camera-to-base transform, measured on the
                                                   twin with marks at known points, stored in a config
    poker-arm calibrate --board [...]              and the camera model (intrinsics, hand-eye) from
                                                   photos of a ChArUco board at many arm poses, with
                                                   its residuals at the deal area and the rack
    poker-arm calibrate --board --connect ENDPOINT the camera model from the running cell (a real
                                                   one): its arm and camera photograph the board
                                                   a person laid on the deal area
"""
from __future__ import annotations

import argparse
import sys

from services.core.cli import service_or_command

from .service import main as serve


def board_on_cell(config, endpoint: str):
    """The board photographed by the running cell's arm and camera, through their services."""
    from dataclasses import replace

    from services.core.cell import Geometry
    from services.core.config import ZenohMode
    from services.core.errors import RemoteError
    from services.core.images import decode_image
    from services.core.poses import matrix_to_pose, pose_to_matrix
    from services.core.zservice import Client, open_session
    from .calibration import board_view_poses, calibrate_board, take_board_views

    i = config.camera.intrinsics
    with open_session(replace(config.zenoh, mode=ZenohMode.CLIENT, connect=(endpoint,))) as session:
        client = Client(session, config.prefix)

        def move(tcp):
            try:
                client.call("arm", "move", {"pose": [float(v) for v in matrix_to_pose(tcp)]}, timeout=120)
            except RemoteError as exc:
                if exc.code == "unreachable_pose":
                    return None
                raise
            return pose_to_matrix(client.state("arm")["pose"])

        def capture():
            return decode_image(client.call("camera", "capture", timeout=30).data, 4 * i.width * i.height)

        centre = (*config.cell.deal_centre, config.cell.table_z)
        return calibrate_board(take_board_views(board_view_poses(Geometry(config.cell), centre), move, capture))


def calibrate(argv) -> int:
    from services.core.cli import endpoint
    from services.core.config import load_config
    from services.core.errors import PokerError
    from .calibration import Calibration, calibrate_board_on_twin, calibrate_on_twin, write_calibration

    parser = argparse.ArgumentParser(prog="poker-arm calibrate")
    parser.add_argument("--config", help="cell config (default: the simulated cell)")
    parser.add_argument("--out", help="config file to store [calibration] in (default: --config, else calibration.toml)")
    parser.add_argument("--board", action="store_true",
                        help="also the camera model from photos of a ChArUco board at several arm poses")
    parser.add_argument("--connect", type=endpoint, metavar="ENDPOINT",
                        help="with --board: photograph the board with the running cell's arm and camera")
    args = parser.parse_args(argv)
    if args.connect and not args.board:
        parser.error("--connect measures the camera model: give --board too")
    try:
        config = load_config(args.config)
        if args.connect:
            return _store_cell_board(args.out or args.config or "calibration.toml", config,
                                     board_on_cell(config, args.connect), Calibration.from_config(config.calibration))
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


def _store_cell_board(path, config, board, affine) -> int:
    from .calibration import write_calibration

    print(f"ChArUco board: {board.views} photos, reprojection {board.reprojection_px:.3f} px RMS; the board lies "
          f"at ({board.board_in_base[0, 3]:.1f}, {board.board_in_base[1, 3]:.1f}, {board.board_in_base[2, 3]:.1f}) mm "
          f"(its corner; cell.table_z is {config.cell.table_z:g}); residuals in mm need marks at known points: "
          "measured on the twin only")
    print(f"stored in {write_calibration(path, affine, board)}")
    return 0


def main(argv=None) -> int:
    return service_or_command(argv, ("calibrate",), serve, lambda argv: calibrate(argv[1:]), __doc__)


if __name__ == "__main__":
    sys.exit(main())
