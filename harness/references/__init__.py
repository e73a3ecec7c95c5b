"""The paper's reference paths (Alg. 1-3) of every episode: the reach path into the target
room and the exploration path over it (``paths``), kept on disk per world (``cache``), and the
references of a world's episodes with the evaluable set that replay and scoring share
(``episodes``)."""
