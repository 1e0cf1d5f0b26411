//! CMA-ES and the coordinator service that streams candidates to workers over gRPC (not written yet: see issue 3).
