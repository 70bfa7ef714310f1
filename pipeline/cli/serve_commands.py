"""`xdiff serve`: a trained policy over a websocket (pipeline/serve), for a robot's control process."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import click
import torch

from pipeline.errors import DataError
from pipeline.serve.server import PolicyServer, PolicyService


@click.command("serve")
@click.option("--policy", "policy_dir", required=True, type=click.Path(path_type=Path),
              help="policy artifact folder (config.json + model.pt)")
@click.option("--rig", "rig_path", required=True, type=click.Path(path_type=Path), help="calibrated rig JSON")
@click.option("--host", default="127.0.0.1", show_default=True)
@click.option("--port", default=8000, show_default=True, type=int, help="0: any free port")
@click.option("--task", default=None, help="the policy's task (default: from the artifact's state columns)")
@click.option("--threads", default=1, show_default=True, help="torch threads")
@click.option("--inference-steps", default=None, type=int, help="DDIM steps (default: the artifact's)")
@click.option("--max-connections", default=8, show_default=True, type=click.IntRange(min=1),
              help="connections open at once; one more is refused with an error (field 'connection')")
@click.option("--max-rate", default=100.0, show_default=True, type=click.FloatRange(min=0),
              help="messages per second per connection (0: no limit); excess ones get an error (field 'rate')")
@click.option("--max-burst", default=100, show_default=True, type=click.IntRange(min=1),
              help="messages a connection may send at once before --max-rate applies")
@click.option("--max-message-bytes", default=None, type=click.IntRange(min=1),
              help="largest message (default: twice one request's pixels + 1 MiB); larger ones close with 1009")
def serve_command(policy_dir: Path, rig_path: Path, host: str, port: int, task: Optional[str], threads: int,
                  inference_steps: Optional[int], max_connections: int, max_rate: float, max_burst: int,
                  max_message_bytes: Optional[int]) -> None:
    """Serve POLICY for the cameras of RIG: images + robot state in, action chunks out (msgpack-numpy)."""
    torch.set_num_threads(int(threads))
    try:
        service = PolicyService.from_paths(policy_dir, rig_path, task)
    except (DataError, FileNotFoundError) as exc:
        raise click.ClickException(str(exc)) from None
    except KeyError as exc:  # a rig or policy config without a required key
        raise click.ClickException(f"missing key {exc} in {rig_path} or {policy_dir}/config.json") from None
    if inference_steps is not None:
        service.policy.set_inference_steps(int(inference_steps))
    try:
        server = PolicyServer(service, host, port, max_connections=max_connections, max_rate=max_rate or None,
                              max_burst=max_burst, max_message_bytes=max_message_bytes)
    except OSError as exc:
        raise click.ClickException(f"cannot listen on {host}:{port}: {exc}") from None
    meta = service.metadata()
    cams = ", ".join(f"{n} {s[1]}x{s[0]}" for n, s in meta["cameras"].items())
    click.echo(f"serving {meta['method']} policy for {meta['task']} ({meta['state_kind']} state; cameras {cams}) "
               f"on ws://{host}:{server.port}", err=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        click.echo("stopped", err=True)


def register(main: click.Group) -> None:
    main.add_command(serve_command)


if __name__ == "__main__":
    serve_command()
