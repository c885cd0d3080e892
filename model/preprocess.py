"""Everything between wire arrays and the tensor-level model: images, prompt tokens, normalization.

Follows openpi's pi0.5 input pipeline:
    images   resize with padding to S x S (aspect kept, centred, zero pad), uint8 -> x/255*2-1, CHW
    state    quantile-normalized with the robot's stats, then tokenized into the prompt
             "Task: {prompt}, State: {256-bin state};\\nAction: " (BOS first, padded with 0)
    actions  the model's normalized (H, 32) chunk -> raw chunk-relative units (inverse quantile map)

Tactile frames get the same image treatment; the caller forms the contact difference
`cur - base` of two such arrays (range [-2, 2]).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import sentencepiece as spm

from model.config import DeployConfig, ModelConfig

NORM_STATS_FILE = "norm_stats.json"
BUNDLED_TINY_TOKENIZER = Path(__file__).parent / "assets" / "tiny_tokenizer.model"
TINY_VOCAB_SIZE = 1024
# ALTER (paper Sec. "Advantage-conditioned offline policy learning"): "The tag is appended to the
# existing task prompt"; at deployment it is always the positive tag. We join it with ", ".
ADVANTAGE_TAG = "Advantage: positive"
ADVANTAGE_NEGATIVE_TAG = "Advantage: negative"  # training only: the lower-ranked samples
ADVANTAGE_SEPARATOR = ", "
STATE_BINS = 256
QUANTILE_EPS = 1e-6  # openpi's epsilon in the quantile normalization


# ------------------------------------------------------------------------------------------ images
def check_image(image: object, field: str) -> np.ndarray:
    """An HxWx3 uint8 array with H, W > 0, or a ValueError naming `field`."""
    if not isinstance(image, np.ndarray):
        raise ValueError(f"{field}: expected HxWx3 uint8 array, got {type(image).__name__}")
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8 or 0 in image.shape:
        raise ValueError(f"{field}: expected HxWx3 uint8, got {image.shape} {image.dtype}")
    return image


def resize_with_pad(image: np.ndarray, size: int) -> np.ndarray:
    """HxWx3 uint8 -> size x size x 3 uint8: aspect-preserving resize, centred, zero padding.

    Geometry as openpi's `image_tools.resize_with_pad`: an image already at the target size is
    returned unchanged; otherwise ratio = max(W/size, H/size), the resized sides are
    int(H/ratio) x int(W/ratio), and the top/left pads are int((size - side)/2). openpi resizes
    with PIL bilinear, which low-pass filters when shrinking; with OpenCV that is INTER_AREA
    (shrinking) and INTER_LINEAR (enlarging).
    """
    image = check_image(image, "image")
    height, width = image.shape[:2]
    if (height, width) == (size, size):
        return image
    ratio = max(width / size, height / size)
    new_h, new_w = max(1, int(height / ratio)), max(1, int(width / ratio))
    shrinking = new_h < height or new_w < width
    resized = cv2.resize(np.ascontiguousarray(image), (new_w, new_h),
                         interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)
    out = np.zeros((size, size, 3), dtype=np.uint8)
    top, left = int((size - new_h) / 2), int((size - new_w) / 2)
    out[top:top + new_h, left:left + new_w] = resized
    return out


def image_to_model(image: np.ndarray, size: int) -> np.ndarray:
    """HxWx3 uint8 -> (3, size, size) float32 in [-1, 1]."""
    resized = resize_with_pad(image, size)
    return (resized.astype(np.float32) / 255.0 * 2.0 - 1.0).transpose(2, 0, 1).copy()


# ----------------------------------------------------------------------------------- normalization
@dataclass
class NormStats:
    """Per-dimension statistics of one quantity (state or actions); pi0.5 uses the quantiles.

    `normalize` / `unnormalize` act on the last axis. An input shorter than the stats uses their
    leading dims (as openpi slices them); dims beyond the stats pass through unchanged (e.g.
    the always-zero padding of the 32-d container when the stats cover fewer dims).
    """

    q01: np.ndarray
    q99: np.ndarray
    mean: np.ndarray
    std: np.ndarray

    def __post_init__(self) -> None:
        for name in ("q01", "q99", "mean", "std"):
            value = np.asarray(getattr(self, name), dtype=np.float32)
            if value.ndim != 1:
                raise ValueError(f"norm stats {name}: expected a 1-D array, got shape {value.shape}")
            if not np.all(np.isfinite(value)):
                raise ValueError(f"norm stats {name}: values must be finite")
            setattr(self, name, value)
        shapes = {name: getattr(self, name).shape for name in ("q01", "q99", "mean", "std")}
        if len(set(shapes.values())) != 1:
            raise ValueError(f"norm stats: q01, q99, mean, std must have one length, got {shapes}")

    @property
    def dim(self) -> int:
        return int(self.q01.shape[0])

    @classmethod
    def identity(cls, dim: int) -> NormStats:
        """q01 = -1, q99 = 1: values in [-1, 1] stay as they are, up to openpi's 1e-6 epsilon."""
        return cls(q01=-np.ones(dim), q99=np.ones(dim), mean=np.zeros(dim), std=np.ones(dim))

    def _split(self, x: np.ndarray) -> tuple[np.ndarray, int]:
        x = np.array(x, dtype=np.float32)  # a copy: dims beyond the stats pass through
        return x, min(x.shape[-1], self.dim)

    def normalize(self, x: np.ndarray) -> np.ndarray:
        """(x - q01) / (q99 - q01 + 1e-6) * 2 - 1 on the dims the stats cover."""
        x, n = self._split(x)
        q01, q99 = self.q01[:n], self.q99[:n]
        x[..., :n] = (x[..., :n] - q01) / (q99 - q01 + QUANTILE_EPS) * 2.0 - 1.0
        return x

    def unnormalize(self, x: np.ndarray) -> np.ndarray:
        """(x + 1) / 2 * (q99 - q01 + 1e-6) + q01 on the dims the stats cover."""
        x, n = self._split(x)
        q01, q99 = self.q01[:n], self.q99[:n]
        x[..., :n] = (x[..., :n] + 1.0) / 2.0 * (q99 - q01 + QUANTILE_EPS) + q01
        return x

    def to_json(self) -> dict[str, list[float]]:
        return {name: getattr(self, name).tolist() for name in ("mean", "std", "q01", "q99")}


def _stats_from_json(data: object, path: Path, key: str) -> NormStats:
    if not isinstance(data, Mapping):
        raise ValueError(f"{path}: key {key!r}: expected an object with mean, std, q01, q99")
    missing = [name for name in ("mean", "std", "q01", "q99") if name not in data]
    if missing:
        raise ValueError(f"{path}: key {key!r} lacks {missing} (expected mean, std, q01, q99)")
    try:
        return NormStats(**{name: np.asarray(data[name], dtype=np.float32)
                            for name in ("q01", "q99", "mean", "std")})
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: key {key!r}: {exc}") from exc


def read_norm_stats_file(path: str | Path) -> dict[str, NormStats]:
    """One openpi norm_stats.json -> {"state": NormStats, "actions": NormStats} (other keys are kept too)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(data, Mapping) or not isinstance(data.get("norm_stats"), Mapping):
        raise ValueError(f"{path}: missing key 'norm_stats' (expected {{\"norm_stats\": {{\"state\": ..., "
                         "\"actions\": ...}}}})")
    stats = data["norm_stats"]
    for key in ("state", "actions"):
        if key not in stats:
            raise ValueError(f"{path}: missing key 'norm_stats.{key}'")
    return {key: _stats_from_json(value, path, f"norm_stats.{key}") for key, value in stats.items()}


def load_norm_stats(checkpoint_dir: str | Path) -> dict[str, dict[str, NormStats]]:
    """Robot / asset id -> {"state", "actions"} from every assets/<id>/norm_stats.json of a checkpoint.

    Asset ids may be nested (openpi uses dataset repo ids such as "org/dataset"); the id is the
    path of the file's folder relative to assets/. No assets/ folder: no stats.
    """
    assets = Path(checkpoint_dir) / "assets"
    if not assets.is_dir():
        return {}
    return {path.parent.relative_to(assets).as_posix(): read_norm_stats_file(path)
            for path in sorted(assets.rglob(NORM_STATS_FILE))}


def save_norm_stats(directory: str | Path, robot: str, stats: Mapping[str, NormStats]) -> Path:
    """Write <directory>/assets/<robot>/norm_stats.json in openpi's format; returns the file's path."""
    for key in ("state", "actions"):
        if key not in stats:
            raise ValueError(f"save_norm_stats: stats lack {key!r}")
    path = Path(directory) / "assets" / robot / NORM_STATS_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"norm_stats": {k: v.to_json() for k, v in stats.items()}}, indent=2) + "\n")
    return path


# --------------------------------------------------------------------------------------- tokenizer
def clean_prompt(prompt: str) -> str:
    return prompt.strip().replace("_", " ").replace("\n", " ")


def discretize_state(state: np.ndarray) -> np.ndarray:
    """Normalized state -> 256 bins, exactly as openpi (no clipping: below -1 gives -1, above 1 gives 255)."""
    return np.digitize(state, bins=np.linspace(-1, 1, STATE_BINS + 1)[:-1]) - 1


class PromptTokenizer:
    """SentencePiece tokenizer producing openpi's PaliGemma prompt tokens."""

    def __init__(self, processor: spm.SentencePieceProcessor, path: Path | None = None):
        self.processor = processor
        self.path = path

    @classmethod
    def from_file(cls, path: str | Path) -> PromptTokenizer:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"tokenizer: no SentencePiece model at {path}")
        processor = spm.SentencePieceProcessor()
        try:
            processor.LoadFromSerializedProto(path.read_bytes())
        except RuntimeError as exc:
            raise ValueError(f"tokenizer: {path} is not a SentencePiece model ({exc})") from exc
        return cls(processor, path)

    @classmethod
    def bundled_tiny(cls) -> PromptTokenizer:
        """The 1024-piece tokenizer shipped for the tiny/mid presets (built by model/assets/)."""
        return cls.from_file(BUNDLED_TINY_TOKENIZER)

    @property
    def vocab_size(self) -> int:
        return self.processor.get_piece_size()

    def state_bin_ids(self) -> list[int] | None:
        """Token id of each state bin as it follows a space in the prompt ("\u2581173"), or None
        when some bin is not a single piece (Gemma splits numbers into digits)."""
        ids = [self.processor.piece_to_id(f"\u2581{b}") for b in range(STATE_BINS)]
        return None if self.processor.unk_id() in ids else ids

    def prompt_text(self, prompt: str, state: np.ndarray | None, advantage: bool | str = False) -> str:
        """The text that is tokenized (pi0.5 format with state, pi0 format without). `advantage`:
        True or "positive" appends the positive tag, "negative" the negative one, False none."""
        text = clean_prompt(prompt)
        if advantage:
            tag = ADVANTAGE_NEGATIVE_TAG if advantage == "negative" else ADVANTAGE_TAG
            if advantage not in (True, "positive", "negative"):
                raise ValueError(f"advantage: expected True, 'positive', 'negative' or False, got "
                                 f"{advantage!r}")
            text = f"{text}{ADVANTAGE_SEPARATOR}{tag}"
        if state is None:
            return text
        bins = " ".join(map(str, discretize_state(np.asarray(state))))
        return f"Task: {text}, State: {bins};\nAction: "

    def encode(self, prompt: str, state: np.ndarray | None, max_len: int,
               advantage: bool | str = False) -> tuple[np.ndarray, np.ndarray]:
        """-> tokens int64 (max_len,), mask bool (max_len,): BOS + prompt tokens, then 0-padding.

        `state` is already normalized to [-1, 1] (1-D); None gives openpi's pi0 format (the
        cleaned prompt then a separately tokenized "\\n").
        """
        if not isinstance(prompt, str):
            raise ValueError(f"prompt: expected a string, got {type(prompt).__name__}")
        if state is not None:
            state = np.asarray(state)
            if state.ndim != 1:
                raise ValueError(f"state: expected a 1-D array, got shape {state.shape}")
        text = self.prompt_text(prompt, state, advantage)
        if state is None:
            ids = self.processor.encode(text, add_bos=True) + self.processor.encode("\n")
        else:
            ids = self.processor.encode(text, add_bos=True)
        if len(ids) > max_len:
            # openpi truncates with a warning; a cut prompt silently drops the state or the
            # "Action:" cue the model was trained with, so we refuse instead.
            raise ValueError(f"prompt {prompt!r}: {len(ids)} tokens (with the state) exceed the model's "
                             f"max_token_len {max_len}; shorten the prompt")
        tokens = np.zeros(max_len, dtype=np.int64)
        tokens[:len(ids)] = ids
        mask = np.zeros(max_len, dtype=bool)
        mask[:len(ids)] = True
        return tokens, mask

    def decode(self, tokens: np.ndarray, mask: np.ndarray | None = None) -> str:
        """Tokens (valid ones per `mask`, BOS dropped) -> text."""
        ids = np.asarray(tokens) if mask is None else np.asarray(tokens)[np.asarray(mask, dtype=bool)]
        return self.processor.decode([int(t) for t in ids])


# ------------------------------------------------------------------------------------ preprocessor
def _finite_vector(x: object, field: str, max_dim: int) -> np.ndarray:
    arr = np.asarray(x)
    if arr.ndim != 1 or arr.dtype.kind not in "fiu" or not 0 < arr.shape[0] <= max_dim:
        raise ValueError(f"{field}: expected a 1-D float array of 1..{max_dim} values, "
                         f"got {arr.shape} {arr.dtype}")
    arr = arr.astype(np.float32)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{field}: values must be finite")
    return arr


class Preprocessor:
    """Per checkpoint: camera/tactile frames -> model arrays, prompt + state -> tokens, actions -> raw."""

    def __init__(self, cfg: ModelConfig, deploy: DeployConfig, tokenizer: PromptTokenizer,
                 norm_stats: Mapping[str, Mapping[str, NormStats]]):
        if tokenizer.vocab_size > cfg.vocab_size:
            raise ValueError(f"tokenizer {tokenizer.path}: {tokenizer.vocab_size} pieces exceed the model's "
                             f"vocab_size {cfg.vocab_size}")
        self.cfg = cfg
        self.deploy = deploy
        self.tokenizer = tokenizer
        self.norm_stats = {robot: dict(stats) for robot, stats in norm_stats.items()}
        self.robots: list[str] = sorted(set(self.norm_stats) | set(deploy.robots)
                                        | ({deploy.default_robot} if deploy.default_robot else set()))

    @classmethod
    def from_checkpoint(cls, checkpoint_dir: str | Path | None, cfg: ModelConfig, deploy: DeployConfig,
                        *, tokenizer: str | Path | None = None,
                        norm_stats: Mapping[str, Mapping[str, NormStats]] | None = None) -> Preprocessor:
        """The tokenizer and the statistics of a checkpoint.

        Tokenizer: `tokenizer` (a path), else the checkpoint folder's tokenizer.model (or openpi's
        paligemma_tokenizer.model), else the local Hugging Face cache of
        google/paligemma-3b-pt-224, else openpi's download cache (model.formats.tokenizer_candidates);
        a model with the bundled tiny vocabulary falls back to the bundled tokenizer. Statistics:
        `norm_stats` (e.g. read from a LeRobot normalizer), else assets/<robot>/norm_stats.json.
        """
        from model.formats import find_tokenizer, tokenizer_candidates

        folder = Path(checkpoint_dir) if checkpoint_dir is not None else None
        found = find_tokenizer(folder, tokenizer)
        if found is not None:
            spm_tokenizer = PromptTokenizer.from_file(found)
        elif cfg.vocab_size == TINY_VOCAB_SIZE:
            spm_tokenizer = PromptTokenizer.bundled_tiny()
        else:
            looked = ", ".join(str(p) for p in tokenizer_candidates(folder))
            raise FileNotFoundError(
                f"tokenizer: a model with vocab_size {cfg.vocab_size} needs the PaliGemma SentencePiece "
                f"model (paligemma_tokenizer.model from gs://big_vision, or tokenizer.model of the Hugging "
                f"Face repo google/paligemma-3b-pt-224); none found (looked at {looked}); put it in the "
                f"checkpoint folder or pass --tokenizer PATH")
        if norm_stats is None:
            norm_stats = load_norm_stats(checkpoint_dir) if checkpoint_dir is not None else {}
        return cls(cfg, deploy, spm_tokenizer, dict(norm_stats))

    # ---- robots and their statistics
    def resolve_robot(self, robot: str | None) -> str | None:
        """The robot whose statistics apply: the named one, else the default, else the only one."""
        if robot is None:
            robot = self.deploy.default_robot
        if robot is None:
            if len(self.norm_stats) > 1:
                raise ValueError(f"robot: this checkpoint has norm stats for {sorted(self.norm_stats)} "
                                 "and no default_robot; name one")
            return next(iter(self.norm_stats), None)
        if not isinstance(robot, str):
            raise ValueError(f"robot: expected a string, got {type(robot).__name__}")
        if robot not in self.robots:
            raise ValueError(f"robot: unknown {robot!r}, expected one of {self.robots}")
        return robot

    def has_stats(self, robot: str | None) -> bool:
        return self.resolve_robot(robot) in self.norm_stats

    def stats(self, robot: str | None) -> dict[str, NormStats] | None:
        """{"state", "actions"} for the robot, None where it has none.

        Without stats values pass unchanged: the q01=-1, q99=1 map made exact (openpi's 1e-6
        epsilon would move a state of 0 from bin 128 to bin 127).
        """
        return self.norm_stats.get(self.resolve_robot(robot))

    # ---- observations
    def camera(self, frame: np.ndarray, *, field: str = "camera frame") -> np.ndarray:
        """uint8 HxWx3 -> (3, S, S) float32 in [-1, 1], S = the vision tower's image size."""
        return image_to_model(check_image(frame, field), self.cfg.vision.image_size)

    def tactile(self, frame: np.ndarray, *, field: str = "tactile frame") -> np.ndarray:
        """uint8 HxWx3 -> (3, S, S) float32 in [-1, 1], S = the tactile encoder's image size."""
        return image_to_model(check_image(frame, field), self.cfg.tactile.encoder.image_size)

    def tokens(self, prompt: str, state: np.ndarray, robot: str | None,
               advantage: bool | str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Prompt + raw state -> (tokens int64 (L,), mask bool (L,)), L = cfg.max_token_len.

        The state's dims are normalized with the robot's stats and tokenized as they come (openpi
        tokenizes before padding the state to the 32-d container), so send the dims the model was
        trained with. `advantage`: the tag to append (None: the checkpoint's deployment rule, the
        positive tag when it was trained advantage-conditioned).
        """
        if not isinstance(prompt, str):
            raise ValueError(f"prompt: expected a string, got {type(prompt).__name__}")
        state = _finite_vector(state, "state", self.cfg.action_dim)
        stats = self.stats(robot)
        normalized = stats["state"].normalize(state) if stats is not None else state
        return self.tokenizer.encode(prompt, normalized, self.cfg.max_token_len,
                                     advantage=self.deploy.advantage_tag if advantage is None else advantage)

    def unnormalize_actions(self, actions: np.ndarray, robot: str | None) -> np.ndarray:
        """(H, action_dim) normalized model output -> chunk-relative raw units, float32."""
        actions = np.asarray(actions)
        if actions.ndim != 2 or actions.shape[1] != self.cfg.action_dim:
            raise ValueError(f"actions: expected shape (H, {self.cfg.action_dim}), got {actions.shape}")
        stats = self.stats(robot)
        return stats["actions"].unnormalize(actions) if stats is not None else actions.astype(np.float32)
