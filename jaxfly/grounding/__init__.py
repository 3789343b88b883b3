"""Language grounding: VLM grid prompts, backends, parsing, depth back-projection."""
