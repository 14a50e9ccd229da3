//! The rth wire contract (gRPC/protobuf). Placeholder until the server issue lands.
