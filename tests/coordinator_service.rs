//! End-to-end tests of the coordinator service (written below).
