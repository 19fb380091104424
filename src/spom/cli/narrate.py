"""`spom narrate`: describe every before/after image (the NR text) into the cache and info file."""

from __future__ import annotations

import sys

from spom.cli.common import at_least, cache_dir, dataset_args, read_data, runtime_args


def register(sub) -> None:
    na = sub.add_parser("narrate", help="describe every before/after image (NR text) into the cache and info file")
    dataset_args(na)
    na.add_argument("--narrator", required=True, help="hf:<model id or folder> | openai:<model> | gemini:<model>")
    na.add_argument("--base-url", default=None, help="API server (default: $OPENAI_BASE_URL / "
                    "$GEMINI_BASE_URL, else the official one), e.g. http://localhost:11434/v1 for Ollama")
    na.add_argument("--api-key-env", default=None,
                    help="environment variable holding the key (default OPENAI_API_KEY; GEMINI_API_KEY or GOOGLE_API_KEY)")
    na.add_argument("--split", nargs="+", default=None, help="splits to narrate (default: all)")
    na.add_argument("--workers", type=int, default=4, help="parallel API calls (a local model uses one) (default: %(default)s)")
    na.add_argument("--retry-failed", action="store_true", help="ask again for images whose narration failed before")
    runtime_args(na, precision=False)  # --device: where a local (hf:) narrator runs
    na.set_defaults(func=run)


def run(a) -> None:
    from spom.narration import create_narrator
    from spom.narration.cache import narrate_dataset

    at_least("--workers", a.workers, 1)
    from spom.device import resolve_device

    narrator = create_narrator(a.narrator, base_url=a.base_url, api_key_env=a.api_key_env,
                               device=resolve_device(a.device))
    ds = read_data(a)
    for s in a.split or []:
        ds.split(s)  # an unknown split is an error before any call
    done, info = narrate_dataset(ds, narrator, cache_dir(a), a.split, retry_failed=a.retry_failed,
                                 workers=a.workers)
    reasons = sorted({r for r in done.errors if r})
    for r in reasons[:5]:
        print(f"narration failed: {r}", file=sys.stderr)
    if len(reasons) > 5:
        print(f"... and {len(reasons) - 5} more failure reasons", file=sys.stderr)
    print(f"{done.summary()} (distinct image+prompt pairs; failed ones have narrative missing)")
    print(f"wrote narratives ({narrator.id}) into {info}")
