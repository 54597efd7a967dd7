"""Raw capture sessions -> episodes: session processing, one demo video -> one episode, video
timing metadata and the AR-to-camera latency fit."""
