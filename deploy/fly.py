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
    # the inertial estimator (VO vs accelerometer, the study's scale Kalman filter) with its vertical excitation
    python deploy/fly.py --vehicle sim --estimator inertial --sim-scale 2 --sim-scene-distance-m 4 --log runs/imu
    # a real vehicle (PX4 OFFBOARD attitude setpoints), USB camera 0
    python deploy/fly.py --vehicle mavlink --connect /dev/ttyAMA0,921600 --camera 0 --calib cam.json \\
        --camera-fps 30 --camera-latency-ms 60 --autopilot px4 --log runs/flight1

Every flight logs to its own folder: ``--log DIR`` if DIR is new or empty (a folder holding anything is
refused), else a new dated folder under ``runs/flight``; no flight log is ever replaced.

Exit status: 0 the flight ended (``summary.json``: ``ended_by`` = plan_complete, duration, a failsafe's name,
ctrl_c or sigterm; ``landed``); 1 invalid input (one ``error:`` line, nothing written) or an error;
2 refused to arm (``summary.json`` ``refused`` names the problem). Ctrl-C or SIGTERM lands the vehicle, also
during arming and take-off; a further Ctrl-C while landing is logged and ignored.
"""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

if __package__ in (None, ""):                         # `python deploy/fly.py`: make `deploy` importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from deploy.vehicles.realism import EFFECTS, RealismError, parse_realism_flags      # noqa: E402  (numpy only)
from diffscale import cli                                                             # noqa: E402  (no numpy)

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
        try:
            v = [cli.number()(x) for x in chunk.split(",")]
        except argparse.ArgumentTypeError:
            v = []
        if len(v) != 3:
            raise argparse.ArgumentTypeError(f"{chunk!r}: expected x,y,z metres (finite numbers)")
        out.append(tuple(v))
    return tuple(out)


def _pair(text: str) -> tuple:
    parts = text.lower().replace("x", ",").split(",")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError("expected two numbers 'a,b'")
    return tuple(cli.number()(x) for x in parts)


def _image_px(text: str) -> tuple:
    w, h = _pair(text)
    if w != int(w) or h != int(h) or not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise argparse.ArgumentTypeError("expected WxH, whole pixels 16..4096")
    return (int(w), int(h))


MAVLINK_NET = ("udp", "udpin", "udpout", "udpbcast", "tcp", "tcpin")


def check_connect(url: str) -> None:
    """A pymavlink URL fly.py can open: ``udpout:HOST:PORT`` (udp, udpin, udpbcast, tcp, tcpin) or a serial
    ``DEVICE[,BAUD]`` that exists (pyserial installed). ValueError naming the flag and value."""
    scheme, sep, rest = url.partition(":")
    if sep and scheme in MAVLINK_NET:
        host, _, port = rest.rpartition(":")
        if not host or not port.isdigit() or not 1 <= int(port) <= 65535:
            raise ValueError(f"--connect = {url!r}: expected {scheme}:HOST:PORT (port 1..65535)")
        return
    dev, _, baud = url.partition(",")
    if baud and (not baud.isdigit() or int(baud) < 1):
        raise ValueError(f"--connect = {url!r}: serial baud rate {baud!r}: expected a positive integer")
    if not dev.startswith(("/dev/", "COM")):
        raise ValueError(f"--connect = {url!r}: expected {'|'.join(MAVLINK_NET)}:HOST:PORT or a serial device "
                         "DEVICE[,BAUD]")
    if dev.startswith("/dev/") and not Path(dev).exists():
        raise ValueError(f"--connect = {url!r}: no such serial device {dev!r}")
    try:
        import serial  # noqa: F401  (pymavlink's serial links)
    except ImportError:
        raise ValueError(f"--connect = {url!r}: serial links need pyserial (pip install 'diffscale[deploy]')") \
            from None


def mavlink_vehicle(args, art, control: str):
    """The MAVLink vehicle of ``fly.py``'s flags and the artifact's vehicle block (also ``deploy.identify``'s)."""
    from deploy.vehicles.mavlink import MavlinkVehicle
    return MavlinkVehicle(args.connect, control=control, rate_hz=args.rate_hz, autopilot=args.autopilot,
                          mass_kg=args.vehicle_mass_kg or art.vehicle["mass_kg"],
                          hover_thrust_norm=art.vehicle["hover_thrust_norm"], lockstep=args.lockstep,
                          max_tilt_rad=art.limits["max_tilt_rad"],
                          vision_message=getattr(args, "vision_message", "odometry"),
                          stream_hz={"HIGHRES_IMU": args.rate_hz} if getattr(args, "estimator", None) == "inertial"
                          else None)


def build_parser() -> argparse.ArgumentParser:
    ap = cli.ArgumentParser(prog="deploy/fly.py", description=__doc__.split("\n\n")[0], exit_code=1,
                            epilog=__doc__.split("\n\n", 1)[1].replace("::", ":").replace("``", ""))  # no RST in --help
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
    ap.add_argument("--vehicle-mass-kg", type=cli.number(0, 100, lo_open=True), default=None,
                    help="mavlink: vehicle mass for the preflight")
    ap.add_argument("--rate-hz", type=cli.number(0, 1000, lo_open=True), default=100.0,
                    help="control/camera loop rate (must equal the artifact's)")
    ap.add_argument("--camera", default=None, help="device index, GStreamer pipeline, video file, or 'sim'")
    ap.add_argument("--calib", default=None, help="camera calibration JSON (fx_px, fy_px, cx_px, cy_px, width_px, ...)")
    ap.add_argument("--camera-fps", type=cli.number(1, 1000), default=None,
                    help="real camera: its frame rate, frames/s (required when the artifact has a camera block)")
    ap.add_argument("--camera-latency-ms", type=cli.number(0, 1000), default=None,
                    help="real camera: capture-to-companion latency, ms (frames are stamped read time - this)")
    ap.add_argument("--duration-s", type=cli.number(0, 3600, lo_open=True), default=60.0,
                    help="max adaptation + RTF time after take-over, s")
    ap.add_argument("--rtf-hover-s", type=cli.number(0, 3600), default=8.0, help="RTF hover after the estimate, s")
    ap.add_argument("--waypoints", type=_waypoints, default=(), help="RTF waypoints 'x,y,z;x,y,z' metres from hold")
    ap.add_argument("--waypoint-hold-s", type=cli.number(0, 3600, lo_open=True), default=4.0,
                    help="hold at each RTF waypoint, s")
    ap.add_argument("--send-vision", action="store_true",
                    help="after the estimate, send the λ̂-scaled VO to the autopilot's EKF (--vision-message)")
    ap.add_argument("--vision-message", choices=("odometry", "vision_position_estimate"), default="odometry",
                    help="mavlink: ODOMETRY (pose, body velocity, covariances, frame ids) or the VISION_POSITION_ESTIMATE "
                         "fallback")
    ap.add_argument("--set-params", action="store_true",
                    help="mavlink: preflight sets the autopilot parameters the flight needs (deploy/README.md, "
                         "'Autopilot parameters') instead of refusing; the hover thrust is never set for you")
    ap.add_argument("--estimator", choices=("stability", "inertial"), default="stability",
                    help="stability: the artifact's law (self-induced oscillation); inertial: the study's scale Kalman "
                         "filter on VO vs accelerometer (HIGHRES_IMU / SCALED_IMU) with a commanded vertical "
                         "excitation (deploy/runtime_inertial.py); holds and lands if not excited enough")
    ap.add_argument("--inertial-accel-mps2", type=cli.number(0, 2, lo_open=True), default=1.0,
                    help="inertial: amplitude of the vertical excitation (acceleration, thrust/mass), m/s² (max 2)")
    ap.add_argument("--inertial-freq-hz", type=cli.number(0.1, 5), default=0.7,
                    help="inertial: frequency of the vertical excitation, Hz")
    ap.add_argument("--inertial-timeout-s", type=cli.number(1, 600), default=45.0,
                    help="inertial: no estimate by then after the take-over: 'not enough excitation', hold, land")
    ap.add_argument("--imu-noise-density", type=cli.number(0, 1, lo_open=True), default=2e-3,
                    help="accelerometer white-noise density, m/s²/√Hz: what the inertial filter assumes (the IMU's "
                         "datasheet) and, with --vehicle sim, what the SITL's accelerometer has")
    ap.add_argument("--imu-bias-walk", type=cli.number(0, 1), default=1e-4,
                    help="accelerometer bias random walk, m/s³/√Hz (filter and SITL, as --imu-noise-density)")
    ap.add_argument("--sim-imu-bias-mps2", type=cli.number(0, 1), default=0.05,
                    help="SITL: 1-sigma initial accelerometer bias per axis, m/s²")
    ap.add_argument("--sim-scale", type=cli.number(0, 1e3, lo_open=True), default=1.0,
                    help="SITL: true world/VO scale λ, m per VO unit")
    ap.add_argument("--sim-scene-distance-m", type=cli.number(0.2, 100), default=4.0,
                    help="SITL: distance to the textured wall, m")
    ap.add_argument("--sim-image-px", type=_image_px, default=(320, 240), help="SITL camera size WxH (default: 320x240)")
    ap.add_argument("--sim-link-loss-at-s", type=cli.number(0), default=None, help="SITL fault: link dies at this sim time")
    ap.add_argument("--sim-vo-blackout", type=_pair, default=None, help="SITL fault: camera dark 't0,t1' (sim s)")
    ap.add_argument("--sim-gust-mps", type=cli.number(0, 50), default=0.0,
                    help="SITL: 1-sigma gust per axis (1-s process), m/s")
    ap.add_argument("--sim-wind-mps", type=_pair, default=(0.0, 0.0), help="SITL: constant wind 'east,north' m/s")
    ap.add_argument("--sim-camera-fps", type=cli.number(1, 1000), default=30.0,
                    help="SITL camera frame rate, frames/s")
    ap.add_argument("--sim-camera-latency-ms", type=cli.number(0, 500), default=50.0,
                    help="SITL camera capture-to-companion latency, ms")
    ap.add_argument("--sim-realism", choices=("on", "off"), default="on",
                    help="SITL effects the study does not model (deploy/vehicles/realism.py); off = the study's twin")
    for eff in EFFECTS:
        ap.add_argument(f"--sim-no-{eff.replace('_', '-')}", dest=f"sim_no_{eff}", action="store_true",
                        help=f"SITL: switch the {eff.replace('_', ' ')} effect off")
    ap.add_argument("--vo-rs-velocity-window-s", type=cli.number(0, 2), default=None,
                    help="VO: window of the least-squares velocity of the rolling-shutter translation term, s (0: the "
                         "VO's constant-velocity filter velocity; default: vo.config.VOConfig's)")
    ap.add_argument("--seed", type=cli.seed, default=0, help="SITL: seed of the vehicle, camera and VO noise")
    ap.add_argument("--log", default=None, help="this flight's log folder, new or empty (flight_log.csv, events.jsonl, "
                                               "summary.json); default: a new dated folder under runs/flight")
    ap.add_argument("-v", "--verbose", action="store_true", help="debug log output")
    return ap


def check_inputs(args):
    """Everything fly.py can check before anything is written: realism flags, the MAVLink URL, the camera
    and its calibration. Returns (realism, camera model from --calib or None); ValueError naming flag and value."""
    try:
        realism = parse_realism_flags(args.sim_realism, [e for e in EFFECTS if getattr(args, f"sim_no_{e}")])
    except RealismError as e:
        raise ValueError(str(e)) from None
    if args.sim_vo_blackout is not None and not 0 <= args.sim_vo_blackout[0] <= args.sim_vo_blackout[1]:
        raise ValueError(f"--sim-vo-blackout = {list(args.sim_vo_blackout)!r}: expected 0 <= t0 <= t1 (sim s)")
    if args.sim_wind_mps is not None and not all(abs(v) <= 50 for v in args.sim_wind_mps):
        raise ValueError(f"--sim-wind-mps = {list(args.sim_wind_mps)!r}: expected |east|, |north| <= 50 m/s")
    calib = None
    if args.vehicle == "mavlink":
        check_connect(args.connect)
        if args.camera != "sim":
            if args.camera is not None and not (args.camera.isdigit() or "!" in args.camera
                                                or Path(args.camera).exists()):
                raise ValueError(f"--camera = {args.camera!r}: expected a device index, a GStreamer pipeline "
                                 "(with '!'), an existing video file, or 'sim'")
            if args.calib is not None:
                from deploy.camera import load_calibration
                try:
                    calib = load_calibration(args.calib)
                except (OSError, ValueError) as e:
                    msg = " ".join(str(e).split())
                    raise ValueError(msg if args.calib in msg else f"--calib = {args.calib!r}: {msg}") from None
    return realism, calib


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from deploy.log import FlightLog, LogDirError, new_flight_dir
    try:                                   # invalid input: one error line, nothing written
        realism, calib = check_inputs(args)
        log_dir = new_flight_dir(args.log)
    except (ValueError, LogDirError) as e:
        return cli.fail(str(e), 1)
    try:
        flog = FlightLog(log_dir, exclusive=True)
    except FileExistsError:                # another fly.py took the folder meanwhile
        return cli.fail(f"--log = {str(log_dir)!r}: another flight is logging there", 1)
    log.info("flight log %s", log_dir)
    from deploy.flight import FlightInterrupt, install_interrupt_handlers
    install_interrupt_handlers()           # Ctrl-C / SIGTERM from here on: the log says which, the vehicle lands
    meta = dict(seed=args.seed, vehicle=args.vehicle, argv=list(sys.argv[1:] if argv is None else argv),
                log_dir=str(log_dir))
    closers = []
    try:
        return _fly(args, argv, flog, meta, realism, calib, closers)
    except FlightInterrupt as e:           # before the Flight owned the vehicle (nothing armed yet)
        if not flog.closed:
            log.warning("%s before arming: nothing flown", e.detail)
            flog.event(0.0, e.name, f"{e.detail} before arming")
            flog.write_summary(dict(meta, refused=None, ended_by=e.name, landed=None, failsafes=[]))
            flog.close()
        return 0
    finally:
        for c in closers:
            c()


def _refuse(flog, meta, why: str) -> int:
    log.error("refusing to arm: %s", why)
    flog.event(0.0, "refused_to_arm", why)
    flog.write_summary(dict(meta, refused=why, ended_by="refused", landed=None, failsafes=[], scale_est=None,
                            scale_true=None, scale_error=None, t_est_s=None, rtf_hover_rmse_m=None))
    flog.close()
    return 2


def _fly(args, argv, flog, meta, realism, calib, closers) -> int:
    from deploy.artifact import ArtifactError, load_artifact
    from deploy.flight import Flight, FlightConfig, PreflightError
    from deploy.vo_adapter import VOAdapter

    if args.artifact is None:
        args.artifact = str(SITL_ARTIFACT if (args.vehicle == "sim" or args.camera == "sim") else DEFAULT_ARTIFACT)
    log.info("artifact %s", args.artifact)
    try:
        art = load_artifact(args.artifact)
    except ArtifactError as e:
        return _refuse(flog, meta, str(e))
    control = args.vehicle_control or "thrust"
    calib_present = True
    sim_camera = args.vehicle == "sim" or args.camera == "sim"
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
        from deploy.vehicles.imu import ImuNoise
        from deploy.vehicles.sim import SimVehicle
        veh = SimVehicle(vehicle=art.vehicle["name"], control=control, rate_hz=args.rate_hz, seed=args.seed,
                         scene_distance_m=args.sim_scene_distance_m, image_px=tuple(int(x) for x in args.sim_image_px),
                         link_loss_at_s=args.sim_link_loss_at_s, gust_mps=args.sim_gust_mps,
                         wind_mps=(args.sim_wind_mps[0], args.sim_wind_mps[1], 0.0),
                         camera_fps=camera["rate_hz"], camera_latency_s=camera["latency_s"], realism=realism,
                         imu=ImuNoise(noise_density=args.imu_noise_density, bias_initial=args.sim_imu_bias_mps2,
                                      bias_walk=args.imu_bias_walk))
        if args.sim_vo_blackout:
            veh.camera.blackout(*args.sim_vo_blackout)
        cam_model, frames, truth = veh.camera.camera, veh.frame, veh.camera.true_center
        meta.update(scale_requested=args.sim_scale, scene_distance_m=args.sim_scene_distance_m,
                    image_px=list(args.sim_image_px), gust_mps=args.sim_gust_mps, wind_mps=list(args.sim_wind_mps))
        sim_scale = args.sim_scale
    else:
        try:
            veh = mavlink_vehicle(args, art, control)
            closers.append(veh.close)
            veh.connect(timeout_s=10.0)
        except (ConnectionError, OSError, ValueError) as e:
            return _refuse(flog, meta, str(e))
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
            from deploy.camera import CaptureFrames
            truth, sim_scale = None, None
            if calib is None:
                calib_present, cam_model = False, None
                frames = None
            else:
                cam_model = calib
                if args.camera is None:
                    return _refuse(flog, meta, "--camera is required with --vehicle mavlink")
                try:
                    frames = CaptureFrames(args.camera, cam_model, latency_s=(camera or {}).get("latency_s", 0.0))
                except (ConnectionError, ValueError) as e:
                    return _refuse(flog, meta, str(e))
                closers.append(frames.close)
    vo_cfg = ({} if args.vo_rs_velocity_window_s is None
              else {"rs_velocity_window_s": float(args.vo_rs_velocity_window_s)})
    vo = (VOAdapter(cam_model, vo_cfg, sim_scale=sim_scale, truth_center=truth)
          if cam_model is not None else None)
    cfg = FlightConfig(duration_s=args.duration_s, rtf_hover_s=args.rtf_hover_s, waypoints=args.waypoints,
                       waypoint_hold_s=args.waypoint_hold_s, send_vision=args.send_vision,
                       set_params=args.set_params)
    controller = None
    meta.update(estimator=args.estimator)
    if args.estimator == "inertial":
        from deploy.runtime_inertial import InertialConfig, InertialEstimator
        if not hasattr(veh, "imu_samples"):
            return _refuse(flog, meta, f"--estimator inertial: the {args.vehicle} vehicle has no accelerometer stream")
        controller = InertialEstimator(art, veh.imu_samples, InertialConfig(
            accel_mps2=args.inertial_accel_mps2, freq_hz=args.inertial_freq_hz, timeout_s=args.inertial_timeout_s,
            accel_density=args.imu_noise_density, bias_walk=args.imu_bias_walk))
    flight = Flight(art, veh, vo, frames, flog, cfg, meta=meta, calib_present=calib_present, camera=camera,
                    truth_at=truth, controller=controller)
    try:
        with flight:
            flight.run()
    except PreflightError:
        return 2
    except KeyboardInterrupt:      # during preflight, arming or take-off: the Flight has landed and logged it
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
