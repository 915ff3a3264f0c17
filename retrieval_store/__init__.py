"""Per-task demo storage, embeddings, FAISS index and k-NN queries."""
