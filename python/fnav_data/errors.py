"""Every exception fnav raises, in one module.

Each class has an importable dotted path (``fnav_data.errors.CorruptDatasetError``), carries its
fields as attributes, and pickles with them, so an error raised in a DataLoader worker reaches
the main process intact (it travels through pickle). The native core raises these classes too.

=========================  ======================================  ============================
class                      what went wrong                         fields
=========================  ======================================  ============================
``InputError``             bad input data (build-shards)           problem, file, record, field
``ImageError``             an image of a batch does not decode     + image (its batch position)
``DatasetExistsError``     the output already holds a dataset      file
``NotADatasetError``       no dataset there (no manifest)          file, reason
``CorruptDatasetError``    stored bytes fail their checksum, or    problem, file, offset,
                           the dataset disagrees with itself       sample, frame
``MissingTargetError``     a sample's cached target is missing     file, sample, frame
``OptionError``            an option the library cannot use        option, detail
``NotFoundError``          something named that does not exist     what, name
``ResourceError``          the OS refused memory, maps, threads    errno
``LostSlotError``          a shared-memory batch changed hands     slot
``UsageError``             an API used in a way it cannot be       —
``EncoderOutputError``     a feature encoder's output is unusable  —
``OutOfRangeError``        an index past the end                   what, index, len
``Interrupted``            a long call stopped on a signal         —
=========================  ======================================  ============================

All but ``Interrupted`` are subclasses of :class:`FnavError`; some also of the built-in a caller
would catch (``OptionError`` and ``UsageError`` of ``ValueError``, ``ResourceError`` of
``OSError``, ``OutOfRangeError`` of ``IndexError``, ``NotFoundError`` of ``LookupError``).
``Interrupted`` is a ``KeyboardInterrupt`` and not an ``Exception``, so that ``except Exception``
does not swallow a Ctrl-C. File system errors are the built-in ``OSError`` subclasses
(``FileNotFoundError``, ``PermissionError``, ...) with ``.filename`` set to the path; a full disk is
``OSError`` with ``errno.ENOSPC``.
"""

from __future__ import annotations

from typing import Any, ClassVar


class FnavError(Exception):
    """Base class of fnav errors. ``str(e)`` is the whole message; the fields say what and where."""

    fields: ClassVar[tuple[str, ...]] = ()

    def __init__(self, message: str = "", **fields: Any) -> None:
        super().__init__(message)
        unknown = set(fields) - set(self.fields)
        if unknown:
            raise TypeError(f"{type(self).__name__} has no field(s) {sorted(unknown)}; it has {self.fields}")
        for name in self.fields:
            setattr(self, name, fields.get(name))

    @property
    def message(self) -> str:
        return str(self.args[0]) if self.args else ""

    def __reduce__(self) -> tuple[Any, ...]:
        return (type(self), (self.message,), {name: getattr(self, name, None) for name in self.fields})

    def __setstate__(self, state: dict[str, Any]) -> None:
        for name, value in state.items():
            setattr(self, name, value)


class InputError(FnavError):
    """Bad input data; ``problem`` (a code such as ``missing_frame``), ``file``, ``record`` (episode
    id, annotation index, line) and ``field`` say what and where."""

    fields = ("problem", "file", "record", "field")


class ImageError(InputError):
    """One image of a batch does not decode; ``image`` is its position in the batch."""

    fields = InputError.fields + ("image",)

    @property
    def reason(self) -> str:
        """What is wrong with the image, without the message's "image N of the batch: "."""
        return self.message.removeprefix(f"image {self.image} of the batch: ")

    def at(self, position: int) -> ImageError:
        """The same error for the image at ``position`` of a larger batch."""
        fields = {name: getattr(self, name) for name in self.fields}
        return ImageError(f"image {position} of the batch: {self.reason}", **{**fields, "image": position})


class DatasetExistsError(FnavError):
    """The output directory already holds a dataset (``file``); pass ``overwrite=True`` to replace it."""

    fields = ("file",)


class NotADatasetError(FnavError):
    """``file`` is not an fnav dataset: no manifest (an interrupted build leaves none), or another format."""

    fields = ("file", "reason")


class CorruptDatasetError(FnavError):
    """A dataset (or feature cache) that does not match what it recorded about itself: ``problem``
    (``checksum``, ``truncated``, ``format``, ``mismatch``, ``stale``, ``unverifiable``, ``undecodable``),
    ``file``, byte ``offset`` and the ``sample`` or ``frame`` being read (None where not known)."""

    fields = ("problem", "file", "offset", "sample", "frame")


class MissingTargetError(FnavError):
    """A sample's next-frame target is not in the feature cache (an unfinished encode-features)."""

    fields = ("file", "sample", "frame")


class OptionError(FnavError, ValueError):
    """An option the library cannot use: ``option`` is its name in the Python API, ``detail`` what
    is wrong with it."""

    fields = ("option", "detail")

    @classmethod
    def invalid(cls, option: str, detail: str) -> OptionError:
        """``OptionError("option: detail")``, the message the core gives its own."""
        return cls(f"{option}: {detail}", option=option, detail=detail)


class NotFoundError(FnavError, LookupError):
    """Something asked for by name that does not exist: ``what`` (e.g. ``feature cache``) and ``name``."""

    fields = ("what", "name")


class ResourceError(FnavError, OSError):
    """The operating system refused a resource (memory, a memory map, threads); ``errno`` says why."""

    fields = ("errno",)


class LostSlotError(FnavError, RuntimeError):
    """A batch in shared memory whose slot changed hands before it was read: the batch is lost
    (never replaced by another); ``slot`` is its slot."""

    fields = ("slot",)


class UsageError(FnavError, ValueError):
    """An API called in a way it cannot be: overlapping output buffers, memory something else can
    see, an object used after it was finished."""


class EncoderOutputError(FnavError, ValueError):
    """A feature encoder returned something the cache cannot store (shape, dtype, NaN/Inf)."""


class OutOfRangeError(FnavError, IndexError):
    """An index past the end: ``what`` (samples, episodes, frames), ``index`` and ``len``."""

    fields = ("what", "index", "len")


class Interrupted(KeyboardInterrupt):
    """A long call (``build_shards``, ``merge``, ``encode_features``) stopped at a safe point
    because a signal handler raised (Ctrl-C's ``KeyboardInterrupt``, its ``__cause__``); the message
    says where it stopped and what became of the work done (a build or merge keeps nothing, a
    feature cache its finished blocks)."""


__all__ = [
    "CorruptDatasetError",
    "DatasetExistsError",
    "EncoderOutputError",
    "FnavError",
    "ImageError",
    "InputError",
    "Interrupted",
    "LostSlotError",
    "MissingTargetError",
    "NotADatasetError",
    "NotFoundError",
    "OptionError",
    "OutOfRangeError",
    "ResourceError",
    "UsageError",
]
