"""The test harness: the real binaries on loopback, stubs generated from proto/, the golden
scenes, MCAP readers and deployment tools. Importable from every test folder (tests/pytest.ini
puts tests/ on the path)."""
from .paths import ARTIFACTS, BINARY, CLIENT, LOADTEST, ROOT
from .server import Server, free_port, health_pb2, health_pb2_grpc, planner_pb2, planner_pb2_grpc

__all__ = ["ARTIFACTS", "BINARY", "CLIENT", "LOADTEST", "ROOT", "Server", "free_port", "health_pb2",
           "health_pb2_grpc", "planner_pb2", "planner_pb2_grpc"]
