"""Reads a Cusgail data set with the official MCAP readers, as a user would.

    python check_dataset.py FILE.mcap

Decodes every protobuf message with `mcap-protobuf-support` (schemas come
from the descriptors embedded in the file), checks that each frame's columns
agree in length, parses the scene messages with the official
`foxglove-schemas-protobuf` classes to confirm Foxglove can display them, and
prints one JSON object with counts per topic.
"""

import json
import sys

from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def main(path):
    counts = {}
    frame_vehicle_rows = 0
    scene_cubes = 0
    scene_lines = 0
    first_info = None
    with open(path, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if schema.name == "cusgail.v1.DatasetInfo" and first_info is None:
                first_info = {"scenario": decoded.scenario_name, "seed": decoded.seed,
                              "features": len(decoded.observation.features)}
            elif schema.name == "cusgail.v1.Frame":
                n = len(decoded.vehicle_id)
                for column in ("s", "d", "x", "y", "heading", "speed", "acceleration", "yaw_rate",
                               "lane", "manoeuvre", "leader_id", "gap"):
                    if len(getattr(decoded, column)) != n:
                        raise SystemExit(f"frame {decoded.index}: column {column} has the wrong length")
                frame_vehicle_rows += n
            elif schema.name == "foxglove.SceneUpdate":
                official = SceneUpdate()
                official.ParseFromString(message.data)
                for entity in official.entities:
                    scene_cubes += len(entity.cubes)
                    scene_lines += len(entity.lines)
    print(json.dumps({"topics": counts, "info": first_info, "vehicle_frames": frame_vehicle_rows,
                      "scene_cubes": scene_cubes, "scene_lines": scene_lines}))


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit(__doc__)
    main(sys.argv[1])
