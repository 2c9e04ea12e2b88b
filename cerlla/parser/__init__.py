"""The semantic parser: language models that map instructions to WVF expressions."""
