"""map_server's loading rules (trinary mode), to check the map exports independently of app/export."""

import json

import numpy as np


def _read_yaml(text: str) -> dict:
    out = {}
    for line in text.splitlines():
        key, value = line.split(":", 1)
        value = value.strip()
        out[key.strip()] = json.loads(value) if value[:1] in "[0123456789-" else value
    return out


def read_pgm(blob: bytes) -> np.ndarray:
    """A P5 PGM by the netpbm rules: magic, whitespace/comment separated width, height, maxval."""
    tokens, i = [], 0
    while len(tokens) < 4:
        while blob[i:i + 1].isspace():
            i += 1
        if blob[i:i + 1] == b"#":
            i = blob.index(b"\n", i) + 1
            continue
        j = i
        while not blob[j:j + 1].isspace():
            j += 1
        tokens.append(blob[i:j].decode())
        i = j
    assert tokens[0] == "P5" and tokens[3] == "255"
    w, h = int(tokens[1]), int(tokens[2])
    pixels = np.frombuffer(blob[i + 1:], np.uint8)
    assert pixels.size == w * h
    return pixels.reshape(h, w)


def map_server_load(pgm: bytes, yaml_text: str) -> tuple[dict, np.ndarray]:
    """What map_server does with an image and its YAML in trinary mode (nav_msgs grid out)."""
    meta = _read_yaml(yaml_text)
    img = read_pgm(pgm).astype(float)
    p = (255.0 - img) / 255.0 if meta["negate"] == 0 else img / 255.0
    grid = np.full(img.shape, -1, np.int8)
    grid[p > meta["occupied_thresh"]] = 100
    grid[p < meta["free_thresh"]] = 0
    return meta, grid[::-1]  # image row 0 is the top of the map: nav_msgs row 0 is its bottom
