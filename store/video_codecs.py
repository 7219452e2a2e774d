"""The codec a dataset's video files really hold, against the codec its ``meta/info.json`` declares.

lerobot's ``aggregate_datasets`` merges datasets by copying their video packets
into the merged files as they are, and declares the first dataset's codec for
all of them. A part whose videos were re-encoded -- lerobot's ``delete_episodes``
writes AV1 whatever the dataset declares -- then ends up in a merged file declared
h264 whose frames of that part do not decode (lerobot 0.4.4 here: the AV1 part's
packets are left out, 46 of 97 frames decode, and no error is raised).
:func:`check_video_codecs` reads each video stream's codec with PyAV (headers
only, no decoding) so that a merge can refuse such a part first (store/README.md).
"""

from __future__ import annotations

from pathlib import Path

from wam4d.errors import Wam4dError
from wam4d.store.dataset_meta import read_info


def declared_codecs(root: str | Path) -> dict[str, str]:
    """``{video key: codec}`` as the dataset's ``meta/info.json`` declares them."""
    info = read_info(root)
    return {key: str((f.get("info") or {}).get("video.codec", ""))
            for key, f in info["features"].items() if f.get("dtype") == "video"}


def stream_codec(path: str | Path) -> str:
    """The codec of the first video stream of ``path`` (``h264``, ``av1``, ``mpeg4``...).

    FFmpeg's canonical codec name, which lerobot records as ``video.codec``; the codec
    context's ``name`` is the decoder's (``libdav1d`` for AV1) and would not compare.
    """
    import av

    with av.open(str(path)) as container:
        return str(container.streams.video[0].codec_context.codec.canonical_name)


def check_video_codecs(roots: list[Path], fix: str) -> None:
    """Refuse datasets ``roots`` (to be merged) unless every video file of every key holds the
    codec the first dataset declares for that key; ``fix`` says what to do about a part."""
    if not roots:
        return
    expected = declared_codecs(roots[0])
    for root in roots:
        declared = declared_codecs(root)
        for key, codec in expected.items():
            if declared.get(key, codec) != codec:
                raise Wam4dError(f"{root / 'meta' / 'info.json'}: declares {key} as "
                                 f"{declared.get(key)!r}, but {roots[0] / 'meta' / 'info.json'} "
                                 f"declares {codec!r}; parts of one dataset need one codec: {fix}")
            for video in sorted((root / "videos" / key).glob("chunk-*/*.mp4")):
                found = stream_codec(video)
                if found != codec:
                    raise Wam4dError(
                        f"{video}: holds {found} video, but the dataset declares {key} as {codec}; "
                        f"the merge copies packets without re-encoding, so its frames would not "
                        f"decode from the merged {codec} file (lerobot's delete_episodes, for one, "
                        f"re-encodes to AV1): {fix}")
