"""Lists a Cusgail server's services through gRPC server reflection with
PyPI's stock client (`grpcio-reflection`, which speaks
`grpc.reflection.v1alpha`), as a user's tool would.

    python reflection_check.py HOST:PORT TOKEN

Prints the service names, one JSON list.
"""

import json
import sys

import grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc


def main(address, token):
    with grpc.insecure_channel(address) as channel:
        stub = reflection_pb2_grpc.ServerReflectionStub(channel)
        request = reflection_pb2.ServerReflectionRequest(list_services="")
        answers = stub.ServerReflectionInfo(iter([request]), metadata=[("authorization", f"Bearer {token}")])
        names = [s.name for answer in answers for s in answer.list_services_response.service]
    print(json.dumps(sorted(names)))


if __name__ == "__main__":
    main(*sys.argv[1:3])
