#!/usr/bin/env python3
"""A model of the persistent expert kernel's producer-warp ring
(kernels-cuda/src/expert_stack.cu, ES_PRODUCER_WARP): the producer fills
slot after slot and completes the slot's `full` mbarrier, the consumer
waits on `full` with the parity of its round, and frees the slot of chunk
j - 2 (one arrival on `empty`) when it takes chunk j; the producer's k-th
refill of a slot waits for the (k-1)-th completion of its `empty`.

mbarrier semantics modelled: a phase completes after `count` arrivals;
`test_wait.parity(P)` is true once the phase of parity P has completed,
i.e. while the current phase's parity differs from P.

Checks, over chunk counts 1..59, ring sizes 3..14 and random interleavings:
no deadlock, the consumer reads chunk j from its slot while chunk j - 1
stays intact, and the producer never overwrites a slot whose chunk the
consumer still holds (j - 1, j).
Run: `python3 scripts/ring-protocol-model.py` (prints "ok").
"""
import random


class MBarrier:
    def __init__(self, count):
        self.count, self.pending, self.phase = count, count, 0

    def arrive(self):
        self.pending -= 1
        if self.pending == 0:
            self.phase += 1
            self.pending = self.count

    def test_wait_parity(self, parity):
        return (self.phase & 1) != parity


def run(total, slots, seed):
    rnd = random.Random(seed)
    full = [MBarrier(1) for _ in range(slots)]  # the 32 lanes' arrivals as one
    empty = [MBarrier(1) for _ in range(slots)]
    data = [None] * slots
    held = []

    def producer():
        slot, rounds = 0, 0
        for j in range(total):
            if rounds > 0:
                while not empty[slot].test_wait_parity((rounds - 1) & 1):
                    yield
            assert all(h % slots != slot for h in held), f"chunk {j} overwrites slot {slot} of {held}"
            data[slot] = ("in flight", j)
            yield
            data[slot] = j
            full[slot].arrive()
            slot += 1
            if slot == slots:
                slot, rounds = 0, rounds + 1
            yield

    def consumer():
        take, rounds, taken, mine = 0, 0, 0, None
        for j in range(total):
            yield  # the consumer's barrier
            if taken == 2:
                held.pop(0)
                empty[take - 2 if take >= 2 else take + slots - 2].arrive()
            else:
                taken += 1
            while not full[take].test_wait_parity(rounds & 1):
                yield
            assert data[take] == j, f"chunk {j}: slot {take} holds {data[take]}"
            held.append(j)
            prev, mine = (mine if j > 0 else None), take
            take += 1
            if take == slots:
                take, rounds = 0, rounds + 1
            for _ in range(rnd.randint(0, 3)):  # using the chunk and the one before (a K and a V tile)
                assert data[mine] == j
                assert prev is None or data[prev] == j - 1, f"chunk {j - 1} overwritten while in use"
                yield

    p, c = producer(), consumer()
    p_done = c_done = False
    for _ in range(10**6):
        if p_done and c_done:
            return
        g = p if (not p_done and (c_done or rnd.random() < 0.5)) else c
        try:
            next(g)
        except StopIteration:
            if g is p:
                p_done = True
            else:
                c_done = True
    raise AssertionError(f"deadlock: {total} chunks, {slots} slots, seed {seed}")


if __name__ == "__main__":
    for total in range(1, 60):
        for slots in range(3, 15):
            for seed in range(5):
                run(total, slots, seed)
    print("ok")
