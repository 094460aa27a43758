"""Writes docs/examples/predict-request.json: a ready POST /predict body (the shipped agent's 128 px
cameras, open_drawer on a live-set seed, depth as 16-bit PNG in millimetres).

    .venv/bin/python docs/examples/make_predict_request.py
    curl -X POST http://127.0.0.1:8000/predict -H 'Content-Type: application/json' \\
         --data @docs/examples/predict-request.json
"""

import json
from pathlib import Path

from backend.service.codec import encode_observation
from sim.env import TaskEnv
from sim.seeds import SEED_SETS

OUT = Path(__file__).with_name("predict-request.json")

with TaskEnv("open_drawer", image_size=128) as env:
    observation = env.reset(SEED_SETS["live"], variation=0)
    body = {"instruction": env.instructions[0], "observation": encode_observation(observation, "png16_mm")}
tmp = OUT.with_name(f".{OUT.name}.tmp")
tmp.write_text(json.dumps(body) + "\n")
tmp.replace(OUT)
print(f"{OUT}: {OUT.stat().st_size / 1024:.0f} KiB, {body['instruction']!r}")
