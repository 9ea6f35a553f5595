# The one place the package version is written (pyproject.toml reads it). It is the workspace
# version of the repository's Cargo.toml: the server, the CLI and this client are released
# together. The API version the client speaks is separate: evadrive_client.API_VERSION, the proto
# package of the generated stubs ("evadrive.v1"). tests/tools/test_python_package.py holds both.
__version__ = "0.1.0"
