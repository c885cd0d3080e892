"""Build the bundled tiny SentencePiece tokenizer (model/assets/tiny_tokenizer.model).

The tiny and mid presets have a 1024-entry vocabulary; this tokenizer fills it. It is trained on
a corpus generated here: robot manipulation task prompts, the pi0.5 prompt format with
discretized state bins "0".."255", and the ALTER advantage tags. Deterministic: the same
sentencepiece version writes the same file.

Layout follows the PaliGemma/Gemma tokenizer where it matters to the model: BPE, byte fallback,
identity normalization, whitespace kept as is, ids pad=0, eos=1, bos=2, unk=3, "\\n" is one piece.
Unlike Gemma, digits are not split, so a state bin such as "173" is usually one token and a
32-dim state fits the tiny preset's 96-token budget.

    python -m model.assets.build_tiny_tokenizer [--out PATH]
"""

from __future__ import annotations

import argparse
import io
import random
from pathlib import Path

import sentencepiece as spm

VOCAB_SIZE = 1024
DEFAULT_PATH = Path(__file__).with_name("tiny_tokenizer.model")

_VERBS = ["pick up", "grasp", "lift", "place", "put", "insert", "push", "pull", "open", "close", "wipe",
          "fold", "pour", "stack", "unstack", "plug", "unplug", "press", "turn", "rotate", "slide",
          "hang", "hand over", "peel", "screw", "unscrew", "squeeze", "flip", "drop", "move", "sort",
          "clean", "scoop", "cut", "tie", "untie", "remove", "take out", "hold", "shake"]
_ADJECTIVES = ["red", "blue", "green", "yellow", "white", "black", "small", "large", "soft", "fragile",
               "empty", "full", "left", "right", "top", "bottom", "wooden", "plastic", "metal", "glass"]
_OBJECTS = ["cube", "block", "cup", "mug", "bottle", "bowl", "plate", "towel", "cloth", "sponge", "egg",
            "banana", "apple", "orange", "tomato", "strawberry", "grape", "usb plug", "cable", "charger",
            "drawer", "door", "lid", "box", "bag", "peg", "hole", "screw", "bolt", "nut", "marker", "pen",
            "spoon", "fork", "knife", "tube", "jar", "can", "book", "shirt", "tissue", "paper", "card",
            "battery", "switch", "button", "knob", "handle", "bread", "chip", "cookie", "tofu", "toy"]
_PLACES = ["into the bowl", "on the plate", "into the box", "in the drawer", "on the table",
           "into the basket", "on the shelf", "into the socket", "into the hole", "next to the cup",
           "on top of the block", "into the bag", "onto the tray", "in the sink", "on the rack",
           "to the left", "to the right", "into the jar", "onto the scale", "in the bin"]
_EXTRAS = ["gently", "carefully", "slowly", "quickly", "without breaking it", "with the left arm",
           "with the right arm", "with both arms", "and then release", "until it clicks", "firmly",
           "without squeezing", "and hand it over", "then return to the start"]
_TAGS = ["Advantage: positive", "Advantage: negative"]


def task_prompt(rng: random.Random) -> str:
    obj = rng.choice(_OBJECTS)
    if rng.random() < 0.6:
        obj = f"{rng.choice(_ADJECTIVES)} {obj}"
    words = [rng.choice(_VERBS), "the", obj]
    if rng.random() < 0.6:
        words.append(rng.choice(_PLACES))
    if rng.random() < 0.3:
        words.append(rng.choice(_EXTRAS))
    prompt = " ".join(words)
    return prompt.capitalize() if rng.random() < 0.3 else prompt


def corpus(seed: int = 0, n_prompts: int = 6000) -> list[str]:
    """Training lines. "\\n" is a user-defined piece, so a pi0.5 prompt is split at it into two lines."""
    rng = random.Random(seed)
    lines = [" ".join(str(b) for b in range(start, start + 16)) for start in range(0, 256, 16)]
    for _ in range(n_prompts):
        prompt = task_prompt(rng)
        if rng.random() < 0.3:
            prompt = f"{prompt}, {rng.choice(_TAGS)}"
        dims = rng.choice([7, 8, 10, 14, 16, 20, 32])
        state = " ".join(str(rng.randrange(256)) for _ in range(dims))
        lines.append(f"Task: {prompt}, State: {state};")
        lines.append("Action: ")
        lines.append(prompt)
    return lines


def build(out: Path = DEFAULT_PATH) -> Path:
    model = io.BytesIO()
    spm.SentencePieceTrainer.train(
        sentence_iterator=iter(corpus()),
        model_writer=model,
        model_type="bpe",
        vocab_size=VOCAB_SIZE,
        character_coverage=1.0,
        byte_fallback=True,
        normalization_rule_name="identity",
        remove_extra_whitespaces=False,
        add_dummy_prefix=False,
        split_digits=False,
        user_defined_symbols=["\n"],
        pad_id=0, eos_id=1, bos_id=2, unk_id=3,
        pad_piece="<pad>", eos_piece="<eos>", bos_piece="<bos>", unk_piece="<unk>",
        num_threads=1,
        shuffle_input_sentence=False,
        input_sentence_size=0,
        minloglevel=2,
    )
    out = Path(out)
    out.write_bytes(model.getvalue())
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_PATH)
    print(build(parser.parse_args().out))


if __name__ == "__main__":
    main()
