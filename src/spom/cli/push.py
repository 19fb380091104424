"""`spom push`: a checkpoint to the Hugging Face Hub, with its generated model card."""

from __future__ import annotations


def register(sub) -> None:
    pu = sub.add_parser("push", help="upload a checkpoint (and its model card) to the Hugging Face Hub")
    pu.add_argument("--checkpoint", required=True, help="checkpoint or run folder")
    pu.add_argument("--repo", required=True, help="Hugging Face repo id, user/name (created if missing)")
    pu.add_argument("--private", action="store_true", help="create the repo private")
    pu.set_defaults(func=run)


def run(a) -> None:
    from spom.model.pretrained import push_folder

    url = push_folder(a.checkpoint, a.repo, private=a.private)  # token: HF_TOKEN or `hf auth login`
    print(f"pushed {a.checkpoint} to {a.repo} ({url})")
