"""Fly the scale estimator: camera -> VO -> numpy runtime -> flight controller, or a SITL flight.

Examples::

    # software in the loop (CPU MuJoCo + rendered wall + the real VO), scale λ = 2, wall at 4 m; by default a
    # 30 fps camera with 50 ms latency and the realism effects on (deploy/vehicles/realism.py)
    python deploy/fly.py --vehicle sim --sim-scale 2 --sim-scene-distance-m 4 --seed 1 --log runs/sitl
    # the study's twin: a frame every control tick, no latency, no realism effects (or --sim-no-<effect>)
    python deploy/fly.py --vehicle sim --sim-camera-fps 100 --sim-camera-latency-ms 0 --sim-realism off --log runs/twin
    # the same through MAVLink against the loopback test autopilot
    python -m deploy.vehicles.loopback_autopilot --port 14560 --lockstep &
    python deploy/fly.py --vehicle mavlink --connect udpout:127.0.0.1:14560 --lockstep --camera sim \\
        --sim-scale 2 --log runs/mav
    # a real vehicle (PX4 OFFBOARD attitude setpoints), USB camera 0
    python deploy/fly.py --vehicle mavlink --connect /dev/ttyAMA0,921600 --camera 0 --calib cam.json \\
        --camera-fps 30 --camera-latency-ms 60 --autopilot px4 --log runs/flight1

Exit status: 0 flown (see summary.json for failsafes), 2 refused to arm (message names the
problem), 1 error.
"""
from __future__ import annotations

import argparse
import logging
import signal
import sys
from pathlib import Path

if __package__ in (None, ""):                         # `python deploy/fly.py`: make `deploy` importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from deploy.vehicles.realism import EFFECTS, RealismError, parse_realism_flags      # noqa: E402  (numpy only)

DEFAULT_ARTIFACT = Path(__file__).resolve().parent / "estimator_default.json"
SITL_ARTIFACT = Path(__file__).resolve().parent / "estimator_sitl.json"     # identify -> tune -> freeze for the SITL
# the earlier hand-set SITL law (100 fps camera, no latency, no realism; α from 18 flights): a comparison row, and
# the plumbing artifact of identification and twin flights (no camera block, so any camera may fly it)
HANDSET_SITL_ARTIFACT = Path(__file__).resolve().parent / "estimator_sitl_handset.json"
log = logging.getLogger("deploy.fly")


def _waypoints(text: str) -> tuple:
    if not text:
        return ()
    out = []
    for chunk in text.split(";"):
        v = [float(x) for x in chunk.split(",")]
        if len(v) != 3:
            raise argparse.ArgumentTypeError(f"--waypoints {chunk!r}: expected x,y,z metres")
        out.append(tuple(v))
    return tuple(out)


def _pair(text: str) -> tuple:
    a, b = text.lower().replace("x", ",").split(",")
    return (float(a), float(b))


def mavlink_vehicle(args, art, control: str):
    """The MAVLink vehicle of ``fly.py``'s flags and the artifact's vehicle block (also ``deploy.identify``'s)."""
    from deploy.vehicles.mavlink import MavlinkVehicle
    return MavlinkVehicle(args.connect, control=control, rate_hz=args.rate_hz, autopilot=args.autopilot,
                          mass_kg=args.vehicle_mass_kg or art.vehicle["mass_kg"],
                          hover_thrust_norm=art.vehicle["hover_thrust_norm"], lockstep=args.lockstep,
                          max_tilt_rad=art.limits["max_tilt_rad"])


def build_parser() -> argparse.ArgumentParser:
    from diffscale.cli import HelpFormatter
    ap = argparse.ArgumentParser(prog="deploy/fly.py", description=__doc__.split("\n\n")[0],
                                 formatter_class=HelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1].replace("::", ":"))    # no RST in --help
    ap.add_argument("--artifact", default=None,
                    help="frozen estimator artifact (deploy.freeze); default deploy/estimator_sitl.json with "
                         "--vehicle sim or --camera sim, else deploy/estimator_default.json")
    ap.add_argument("--vehicle", choices=("sim", "mavlink"), default="sim",
                    help="sim: the SITL (CPU MuJoCo, rendered wall, real VO); mavlink: a flight controller")
    ap.add_argument("--connect", default="udpout:127.0.0.1:14560", help="pymavlink URL (mavlink vehicle)")
    ap.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4",
                    help="mode names: PX4 OFFBOARD / ArduPilot GUIDED_NOGPS")
    ap.add_argument("--lockstep", action="store_true",
                    help="mavlink: one tick per autopilot reply (loopback/SITL autopilots), not wall-clock paced")
    ap.add_argument("--vehicle-control", choices=("thrust", "velocity"), default=None,
                    help="what the vehicle accepts (default: thrust); preflight refuses an artifact of another mode")
    ap.add_argument("--vehicle-mass-kg", type=float, default=None, help="mavlink: vehicle mass for the preflight")
    ap.add_argument("--rate-hz", type=float, default=100.0, help="control/camera loop rate (must equal the artifact's)")
    ap.add_argument("--camera", default=None, help="device index, GStreamer pipeline, video file, or 'sim'")
    ap.add_argument("--calib", default=None, help="camera calibration JSON (fx_px, fy_px, cx_px, cy_px, width_px, ...)")
    ap.add_argument("--camera-fps", type=float, default=None,
                    help="real camera: its frame rate, frames/s (required when the artifact has a camera block)")
    ap.add_argument("--camera-latency-ms", type=float, default=None,
                    help="real camera: capture-to-companion latency, ms (frames are stamped read time - this)")
    ap.add_argument("--duration-s", type=float, default=60.0, help="max adaptation + RTF time after take-over, s")
    ap.add_argument("--rtf-hover-s", type=float, default=8.0, help="RTF hover after the estimate, s")
    ap.add_argument("--waypoints", type=_waypoints, default=(), help="RTF waypoints 'x,y,z;x,y,z' metres from hold")
    ap.add_argument("--waypoint-hold-s", type=float, default=4.0, help="hold at each RTF waypoint, s")
    ap.add_argument("--send-vision", action="store_true", help="after the estimate, send scaled VISION_POSITION_ESTIMATE")
    ap.add_argument("--sim-scale", type=float, default=1.0, help="SITL: true world/VO scale λ, m per VO unit")
    ap.add_argument("--sim-scene-distance-m", type=float, default=4.0, help="SITL: distance to the textured wall, m")
    ap.add_argument("--sim-image-px", type=_pair, default=(320, 240), help="SITL camera size WxH (default: 320x240)")
    ap.add_argument("--sim-link-loss-at-s", type=float, default=None, help="SITL fault: link dies at this sim time")
    ap.add_argument("--sim-vo-blackout", type=_pair, default=None, help="SITL fault: camera dark 't0,t1' (sim s)")
    ap.add_argument("--sim-gust-mps", type=float, default=0.0, help="SITL: 1-sigma gust per axis (1-s process), m/s")
    ap.add_argument("--sim-wind-mps", type=_pair, default=(0.0, 0.0), help="SITL: constant wind 'east,north' m/s")
    ap.add_argument("--sim-camera-fps", type=float, default=30.0, help="SITL camera frame rate, frames/s")
    ap.add_argument("--sim-camera-latency-ms", type=float, default=50.0,
                    help="SITL camera capture-to-companion latency, ms")
    ap.add_argument("--sim-realism", choices=("on", "off"), default="on",
                    help="SITL effects the study does not model (deploy/vehicles/realism.py); off = the study's twin")
    for eff in EFFECTS:
        ap.add_argument(f"--sim-no-{eff.replace('_', '-')}", dest=f"sim_no_{eff}", action="store_true",
                        help=f"SITL: switch the {eff.replace('_', ' ')} effect off")
    ap.add_argument("--seed", type=int, default=0, help="SITL: seed of the vehicle, camera and VO noise")
    ap.add_argument("--log", default="runs/flight", help="log directory (flight_log.csv, events.jsonl, summary.json)")
    ap.add_argument("-v", "--verbose", action="store_true", help="debug log output")
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from deploy.artifact import ArtifactError, load_artifact
    from deploy.flight import Flight, FlightConfig, PreflightError
    from deploy.log import FlightLog
    from deploy.vo_adapter import VOAdapter

    flog = FlightLog(args.log)
    meta = dict(seed=args.seed, vehicle=args.vehicle, argv=list(sys.argv[1:] if argv is None else argv))
    if args.artifact is None:
        args.artifact = str(SITL_ARTIFACT if (args.vehicle == "sim" or args.camera == "sim") else DEFAULT_ARTIFACT)
    log.info("artifact %s", args.artifact)
    try:
        art = load_artifact(args.artifact)
    except ArtifactError as e:
        log.error("refusing to arm: %s", e)
        flog.event(0.0, "refused_to_arm", str(e))
        flog.write_summary(dict(meta, refused=str(e), landed=None, failsafes=[], scale_est=None, scale_true=None,
                                scale_error=None, t_est_s=None, rtf_hover_rmse_m=None))
        flog.close()
        return 2
    control = args.vehicle_control or "thrust"
    calib_present = True
    closers = []
    sim_camera = args.vehicle == "sim" or args.camera == "sim"
    try:
        realism = parse_realism_flags(args.sim_realism, [e for e in EFFECTS if getattr(args, f"sim_no_{e}")])
    except RealismError as e:
        log.error("%s", e)
        return 1
    for flag, v, lo, hi in (("--sim-camera-fps", args.sim_camera_fps, 1.0, 1000.0),
                            ("--sim-camera-latency-ms", args.sim_camera_latency_ms, 0.0, 500.0),
                            ("--camera-fps", args.camera_fps, 1.0, 1000.0),
                            ("--camera-latency-ms", args.camera_latency_ms, 0.0, 1000.0)):
        if v is not None and not lo <= v <= hi:
            log.error("%s %r: expected %g..%g", flag, v, lo, hi)
            return 1
    if args.vehicle != "sim":          # the loopback autopilot flies its own vehicle: camera effects only here
        realism = realism.without("thrust_curve", "battery_sag", "rotor_drag")
    if sim_camera:
        camera = {"rate_hz": args.sim_camera_fps, "latency_s": args.sim_camera_latency_ms / 1e3}
        meta.update(camera=camera, realism=realism.as_dict())
    else:
        camera = ({"rate_hz": args.camera_fps, "latency_s": args.camera_latency_ms / 1e3}
                  if args.camera_fps is not None and args.camera_latency_ms is not None else None)
        meta.update(camera=camera)
    if args.vehicle == "sim":
        from deploy.vehicles.sim import SimVehicle
        veh = SimVehicle(vehicle=art.vehicle["name"], control=control, rate_hz=args.rate_hz, seed=args.seed,
                         scene_distance_m=args.sim_scene_distance_m, image_px=tuple(int(x) for x in args.sim_image_px),
                         link_loss_at_s=args.sim_link_loss_at_s, gust_mps=args.sim_gust_mps,
                         wind_mps=(args.sim_wind_mps[0], args.sim_wind_mps[1], 0.0),
                         camera_fps=camera["rate_hz"], camera_latency_s=camera["latency_s"], realism=realism)
        if args.sim_vo_blackout:
            veh.camera.blackout(*args.sim_vo_blackout)
        cam_model, frames, truth = veh.camera.camera, veh.frame, veh.camera.true_center
        meta.update(scale_requested=args.sim_scale, scene_distance_m=args.sim_scene_distance_m,
                    image_px=list(args.sim_image_px), gust_mps=args.sim_gust_mps, wind_mps=list(args.sim_wind_mps))
        sim_scale = args.sim_scale
    else:
        veh = mavlink_vehicle(args, art, control)
        closers.append(veh.close)
        try:
            veh.connect(timeout_s=10.0)
        except ConnectionError as e:
            log.error("refusing to arm: %s", e)
            flog.event(0.0, "refused_to_arm", str(e))
            flog.write_summary(dict(meta, refused=str(e), failsafes=[]))
            flog.close()
            return 2
        if args.camera == "sim":
            from deploy.vehicles.sim_camera import SimCamera, StatePoseSource
            simcam = SimCamera(args.sim_scene_distance_m, width_px=int(args.sim_image_px[0]),
                               height_px=int(args.sim_image_px[1]), seed=args.seed + 1, camera_fps=camera["rate_hz"],
                               camera_latency_s=camera["latency_s"], realism=realism)
            if args.sim_vo_blackout:
                simcam.blackout(*args.sim_vo_blackout)
            cam_model, truth, sim_scale = simcam.camera, simcam.true_center, args.sim_scale
            frames = StatePoseSource(simcam)      # poses of the telemetry ticks (vehicle effects: the autopilot's)
            meta.update(scale_requested=args.sim_scale, scene_distance_m=args.sim_scene_distance_m)
        else:
            from deploy.camera import CaptureFrames, load_calibration
            truth, sim_scale = None, None
            if args.calib is None:
                calib_present, cam_model = False, None
                frames = None
            else:
                cam_model = load_calibration(args.calib)
                if args.camera is None:
                    log.error("refusing to arm: --camera is required with --vehicle mavlink")
                    return 2
                frames = CaptureFrames(args.camera, cam_model, latency_s=(camera or {}).get("latency_s", 0.0))
                closers.append(frames.close)
    vo = VOAdapter(cam_model, sim_scale=sim_scale, truth_center=truth) if cam_model is not None else None
    cfg = FlightConfig(duration_s=args.duration_s, rtf_hover_s=args.rtf_hover_s, waypoints=args.waypoints,
                       waypoint_hold_s=args.waypoint_hold_s, send_vision=args.send_vision)
    flight = Flight(art, veh, vo, frames, flog, cfg, meta=meta, calib_present=calib_present, camera=camera,
                    truth_at=truth)
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    # Ctrl-C / SIGINT lands even when the parent ignored SIGINT (a background job of a non-interactive
    # shell, some service managers): Python then installs no KeyboardInterrupt handler of its own
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with flight:
            flight.run()
    except PreflightError:
        return 2
    finally:
        for c in closers:
            c()
    return 0


if __name__ == "__main__":
    sys.exit(main())
