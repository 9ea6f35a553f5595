"""Reading the server's MCAP recordings with PyPI's mcap + mcap-protobuf-support, and
drawing a recorded Foxglove SceneUpdate with matplotlib."""
import glob
import subprocess
from pathlib import Path

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from .paths import CLIENT


def files(d):
    return sorted(glob.glob(str(Path(d) / "*.mcap")))


def read(d):
    """[(topic, schema name, message record, decoded)] over every file of a recording, and the
    files' `evadrive` metadata."""
    out, meta = [], {}
    for f in files(d):
        with open(f, "rb") as fh:
            r = make_reader(fh, decoder_factories=[DecoderFactory()])
            for sch, ch, m, msg in r.iter_decoded_messages():
                out.append((ch.topic, sch.name, m, msg))
            for md in r.iter_metadata():
                if md.name == "evadrive":
                    meta.update(md.metadata)
    return out, meta


def by_sequence(msgs, topic):
    return {m.sequence: msg for t, _, m, msg in msgs if t == topic}


def client(*args, check=True, timeout=60):
    r = subprocess.run([str(CLIENT), *map(str, args)], capture_output=True, text=True, timeout=timeout)
    if check and r.returncode != 0:
        raise AssertionError(f"evadrive-client {args} -> {r.returncode}\n{r.stdout}\n{r.stderr}")
    return r


def render(update, path, title=""):
    """Draws a foxglove.SceneUpdate (its line strips and cubes, top view) to a PNG."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    fig, ax = plt.subplots(figsize=(7, 6), dpi=110)
    labelled = set()
    order = {"candidates": 1, "history": 2, "front": 3, "ego": 4, "final": 5}
    for e in sorted(update.entities, key=lambda e: order.get(e.id, 0)):
        for line in e.lines:
            c = (line.color.r, line.color.g, line.color.b, line.color.a)
            # Foxglove's x is forward and y left: draw x up, y to the left.
            xs = [-p.y for p in line.points]
            ys = [p.x for p in line.points]
            ax.plot(xs, ys, color=c, lw=max(0.6, line.thickness * 8), zorder=order.get(e.id, 0),
                    label=None if e.id in labelled else e.id)
            labelled.add(e.id)
        for cube in e.cubes:
            c = (cube.color.r, cube.color.g, cube.color.b, cube.color.a)
            px, py = cube.pose.position.x, cube.pose.position.y
            ax.add_patch(Rectangle((-py - cube.size.y / 2, px - cube.size.x / 2), cube.size.y, cube.size.x,
                                   color=c, zorder=4, label=None if e.id in labelled else e.id))
            labelled.add(e.id)
    ax.set_aspect("equal")
    ax.set_xlabel("lateral (m, right +; Foxglove y is left +)")
    ax.set_ylabel("x forward (m)")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
