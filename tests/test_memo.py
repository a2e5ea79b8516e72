"""vcm.codec.memo.BoundedMemo: bounds by entries and bytes, oldest first, safe across threads."""

from __future__ import annotations

import threading

from vcm.codec.memo import BoundedMemo


def test_entries_bytes_and_large_items():
    m: BoundedMemo[bytes] = BoundedMemo(max_entries=3, max_bytes=10, max_item_bytes=6, size_of=len)
    m.put("a", b"1234")
    m.put("b", b"1234")
    assert m.get("a") == b"1234" and len(m) == 2
    m.put("c", b"1234")  # 12 bytes > 10: the oldest goes
    assert m.get("a") is None and m.get("b") == b"1234" and m.get("c") == b"1234"
    m.put("d", b"1234567")  # over max_item_bytes: never kept, nothing dropped for it
    assert m.get("d") is None and len(m) == 2
    m.put("e", b"1")
    m.put("f", b"1")  # the fourth entry: the oldest ("b") goes
    assert m.get("b") is None and [m.get(k) for k in "cef"] == [b"1234", b"1", b"1"]
    m.put("c", b"12")  # replacing counts the new size only
    assert m.get("c") == b"12" and len(m) == 3
    m.clear()
    assert len(m) == 0 and m.get("c") is None


def test_threads_insert_and_evict_without_errors():
    m: BoundedMemo[int] = BoundedMemo(max_entries=8, max_bytes=1 << 20, max_item_bytes=1 << 20,
                                      size_of=lambda v: 1)
    errors: list[BaseException] = []

    def work(base: int) -> None:
        try:
            for i in range(20_000):
                m.put((base, i), i)
                m.get((base, i - 1))
        except BaseException as e:  # noqa: BLE001 - any error fails the test below
            errors.append(e)

    threads = [threading.Thread(target=work, args=(t,)) for t in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(m) == 8
