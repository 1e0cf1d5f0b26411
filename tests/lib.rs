//! Shared helpers for the end-to-end tests in this folder (coordinator and workers in one process).
