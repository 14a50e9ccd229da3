//! Thin rth clients. Placeholder until the server issue lands.
