"""`moca3d serve`: the Predictor behind a local HTTP service and a page (moca3d_cli/serve/, docs/serve.md).

Safe by default: loopback only unless `--host` names another address, and then only with a bearer
`--token` or an explicit `--no-auth`. One worker process serves the model loaded here; `--workers N`
hands uvicorn's supervisor the settings and each worker loads its own copy, after a throw-away child
process has loaded it once: a bad checkpoint is one error line (not N workers restarted forever),
and the supervisor holds no model copy. SIGTERM drains the requests in flight and exits 0.
"""

from __future__ import annotations

import ipaddress
import json
import multiprocessing
import os
import signal
import socket
from pathlib import Path

from .. import __version__
from ..artifacts import cached_sha256
from ..config.serve import ServeConfig
from ..console import log
from ..devices import configure_threads, free_cores
from ..errors import MocaError
from ..recipe_loader import from_dict, to_dict
from ..serve.guard import allowed_hosts as allowed

ENV_SETTINGS = "MOCA3D_SERVE_SETTINGS"     # JSON handed from `moca3d serve` to each worker process


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_exposure(host: str, token: str | None, no_auth: bool) -> None:
    """Another machine may reach a non-loopback address: it must be a decision, with a token or without."""
    if token is not None and not token.strip():
        raise MocaError("--token: empty; pass a secret string (or set MOCA3D_SERVE_TOKEN)")
    if token is not None and no_auth:
        raise MocaError("--token and --no-auth: choose one")
    if not is_loopback(host) and token is None and not no_auth:
        raise MocaError(f"--host {host}: other machines can reach this address; pass --token SECRET (clients send "
                        f"'Authorization: Bearer SECRET') or --no-auth to serve it open")


def check_budget(cfg: ServeConfig) -> None:
    if cfg.max_decoded_pixels < cfg.max_image_pixels:
        raise MocaError(f"serve.max_decoded_pixels = {cfg.max_decoded_pixels} is under serve.max_image_pixels = "
                        f"{cfg.max_image_pixels}: the largest picture allowed could never be decoded; raise it")


def check_port_free(host: str, port: int) -> None:
    """Fail before the model loads (seconds) rather than after, when the address is taken."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as exc:
            raise MocaError(f"--host {host} --port {port}: cannot listen there ({exc.strerror or exc}); pick another "
                            f"--port") from None


def load(settings: dict):
    """-> (Predictor, ServeConfig, the /v1/model answer) for one worker, from `run_serve`'s settings."""
    import cv2

    from ..predictor import Predictor

    cfg = from_dict(ServeConfig, settings["cfg"], "serve settings")
    configure_threads(cfg.threads or max(1, free_cores() // (cfg.workers * cfg.model_threads)))
    # Requests decode and letterbox in threads of their own, side by side; OpenCV's pool on top (a thread per
    # core, spinning after each call) only queued for the cores the model threads need: even with one client,
    # the request threads sat runnable waiting for a CPU several times longer with it than without.
    cv2.setNumThreads(1)
    predictor = Predictor.from_files(settings["checkpoint"], settings["backbone"], device=cfg.device or "auto",
                                     dtype=cfg.dtype, batch_size=cfg.max_batch_images)
    net, mc = predictor.backbone, predictor.model.config
    info = {
        "checkpoint": {"id": settings["checkpoint"], "file": Path(predictor.checkpoint).name,
                       "sha256": cached_sha256(predictor.checkpoint), "head": mc.head, "input_size": mc.input_size,
                       "cube": predictor.cube},
        "backbone": {"id": settings["backbone"], "name": net.name, "sha256": net.checkpoint_sha256,
                     "format": net.source_format},
        # the recipe the serve: settings came from, not the model's (a checkpoint does not record its recipe's name)
        "serve_recipe": settings["recipe"], "device": str(predictor.device),
        "dtype": str(net.dtype).removeprefix("torch."), "workers": cfg.workers, "version": __version__,
        "limits": {k: v for k, v in to_dict(cfg).items() if k not in ("host", "port")},
    }
    return predictor, cfg, info


def create_app_from_env():
    """uvicorn's factory in each worker process: load this worker's model copy, then serve it."""
    from ..serve.app import create_app
    from ..serve.connections import configure

    settings = json.loads(os.environ[ENV_SETTINGS])
    predictor, cfg, info = load(settings)
    configure(cfg.head_timeout_s)
    return create_app(predictor, cfg, info, settings.get("token"), allowed(cfg.host, settings["allowed_hosts"]))


def load_error(settings: dict) -> str | None:
    """In a child process: the MocaError that loading these settings raises, or None."""
    try:
        load(settings)
    except MocaError as exc:
        return str(exc)
    return None


def check_loads(settings: dict) -> None:
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        error = pool.apply(load_error, (settings,))
    if error is not None:
        raise MocaError(error)


def run_serve(cfg: ServeConfig, checkpoint: str, backbone: str, *, token: str | None = None, no_auth: bool = False,
              recipe: str = "omni3d_paper", allowed_hosts: list[str] | None = None) -> None:
    """Serve until SIGTERM or Ctrl-C; `allowed_hosts`: `Host` names served besides loopback ones (serve/guard.py)."""
    import uvicorn

    from ..serve.connections import configure, raise_file_limit

    check_exposure(cfg.host, token, no_auth)
    check_budget(cfg)
    check_port_free(cfg.host, cfg.port)
    raise_file_limit()
    settings = {"cfg": to_dict(cfg), "checkpoint": str(checkpoint), "backbone": str(backbone), "token": token,
                "recipe": recipe, "allowed_hosts": list(allowed_hosts or [])}
    # h11 protocol with a deadline for each request head, uvicorn's keep-alive timeout for idle connections
    # (serve/connections.py): neither a silent nor a one-byte-a-second client holds a socket for long.
    common = {"host": cfg.host, "port": cfg.port, "timeout_graceful_shutdown": int(cfg.request_timeout_s) + 5,
              "log_level": "warning", "http": configure(cfg.head_timeout_s), "timeout_keep_alive": cfg.keep_alive_s}
    if cfg.workers == 1:
        predictor, cfg, info = load(settings)
    else:
        check_loads(settings)
    where = f"http://{'[' + cfg.host + ']' if ':' in cfg.host else cfg.host}:{cfg.port}"
    log(f"serve: {Path(checkpoint).name}, {cfg.workers} worker(s): the page at {where}/, "
        f"POST {where}/v1/predict, the API at {where}/docs" + ("" if token is None else " (bearer token required)"))
    # uvicorn re-raises the SIGTERM it drained for; absorbed here, so that a drained server exits 0.
    signal.signal(signal.SIGTERM, lambda *_: None)
    if cfg.workers == 1:
        from ..serve.app import create_app

        app = create_app(predictor, cfg, info, token, allowed(cfg.host, settings["allowed_hosts"]))
        uvicorn.run(app, **common)
        return
    os.environ[ENV_SETTINGS] = json.dumps(settings)
    uvicorn.run("moca3d_cli.stages.serve:create_app_from_env", factory=True, workers=cfg.workers, **common)
