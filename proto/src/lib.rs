//! The gRPC contract between the CMA-ES coordinator and its workers (not written yet: see issue 3).
