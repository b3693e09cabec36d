"""The application: the `uwbquad` command line, the launcher and its machine manifests."""
