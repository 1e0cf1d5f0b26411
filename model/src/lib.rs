//! V (the VAE), M (the LSTM memory) and C (the linear controller) in candle (not written yet: see issue 4).
