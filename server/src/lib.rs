//! The rth network service. Placeholder until the server issue lands.
