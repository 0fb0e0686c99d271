"""One Modbus TCP connection owned by a driver: pymodbus's async client on a private event loop.

The loop runs in a thread the link starts in ``connect()`` and joins in ``close()``; the driver's
sync methods hand it a coroutine and wait a bounded time for the answer, so a call from any
thread never blocks longer than its deadline. pymodbus serialises requests on the connection,
so a call made while another is in flight waits for at most that one request.

Failure policy, the same for every Modbus device of the cell:
- every request has a deadline (``timeout``); a missed reply is an error at once, no retries: the
  interlock monitor polls again at its own rate, and a stale reading is itself a trip;
- a missed reply or a dropped connection takes the link down: the connection is closed so a late
  reply can never be taken for the answer to a later request;
- while the link is down, calls fail fast with DeviceUnavailable; the first call after the back-off
  (``backoff_min`` doubling up to ``backoff_max``) reconnects, and runs the driver's ``on_connect``
  step (its safe state) before anything else goes out.

The loop thread and the bounded wait are ``drivers.link.LoopExecutor``, the back-off is
``drivers.link.Reconnect``: the same code as the other drivers' links.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable, Sequence
from contextlib import suppress
from typing import Any, TypeVar

import structlog
from pydantic import BaseModel, ConfigDict, Field, model_validator

from cellctl.core.errors import (
    DeviceError,
    DeviceTimeout,
    DeviceUnavailable,
    ProtocolError,
)
from drivers.link import LoopExecutor, Reconnect
from drivers.modbus_map import BIT_TABLES, EXCEPTION_NAMES, Image, Span, WordOrder
from drivers.registry import require

T = TypeVar("T")
_log = structlog.get_logger(__name__)


class LinkOptions(BaseModel):
    """Link settings every Modbus driver takes, in its ``[driver.<kind>]`` table."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    timeout: float = Field(0.25, gt=0, le=10)  # seconds to wait for one reply
    connect_timeout: float = Field(1.0, gt=0, le=30)  # seconds to open the TCP connection
    backoff_min: float = Field(0.1, gt=0)  # seconds before the first reconnect attempt
    backoff_max: float = Field(2.0, gt=0)  # the back-off doubles up to this
    word_order: WordOrder = "big"  # 32-bit values: "big" = high word first (ABCD), "little" = CDAB
    max_read_gap: int = Field(8, ge=0, le=100)  # unused addresses one read may span to save a round trip

    @model_validator(mode="after")
    def _backoff_order(self) -> "LinkOptions":
        if self.backoff_min > self.backoff_max:
            raise ValueError(f"backoff_min ({self.backoff_min}) must not exceed backoff_max ({self.backoff_max})")
        return self


class ModbusIO:
    """Requests on the live connection with errors in the cell's terms; used on the link's loop only."""

    def __init__(self, link: "ModbusLink", client: Any) -> None:
        self._link = link
        self._client = client
        self.unit = link.unit
        self.word_order = link.options.word_order

    async def _request(self, what: str, request: Callable[[], Awaitable[Any]]) -> Any:
        """``request`` makes the pymodbus call: pymodbus raises "not connected" at the call, not the await."""
        link = self._link
        where = f"{what} at {link.host}:{link.port} unit {link.unit}"
        try:
            response = await asyncio.wait_for(request(), link.options.timeout)
        except TimeoutError:
            raise DeviceTimeout(f"no reply to {where} within {link.options.timeout * 1000:.0f} ms", device=link.device) from None
        except link.errors.ConnectionException as exc:
            raise DeviceUnavailable(f"{where}: connection lost ({exc})", device=link.device) from None
        except link.errors.ModbusIOException as exc:
            raise DeviceTimeout(f"no reply to {where} ({exc})", device=link.device) from None
        except OSError as exc:
            raise DeviceUnavailable(f"{where}: {exc}", device=link.device) from None
        if response.isError():
            code = getattr(response, "exception_code", None)
            name = EXCEPTION_NAMES.get(code, "unknown exception code")
            raise ProtocolError(f"{where}: the device answered {response} ({name})", device=link.device)
        return response

    async def read(self, span: Span) -> list[bool] | list[int]:
        c, what = self._client, f"read {span.table} {span.address}..{span.address + span.count - 1}"
        fn = {
            "coil": c.read_coils,
            "discrete_input": c.read_discrete_inputs,
            "holding_register": c.read_holding_registers,
            "input_register": c.read_input_registers,
        }[span.table]
        response = await self._request(what, lambda: fn(span.address, count=span.count, device_id=self.unit))
        values = list(response.bits if span.table in BIT_TABLES else response.registers)
        if len(values) < span.count:
            raise ProtocolError(f"{what}: asked for {span.count} values, the device answered {response}", device=self._link.device)
        return values[: span.count]

    async def read_image(self, spans: Sequence[Span]) -> Image:
        image = Image()
        for span in spans:
            image.put(span, await self.read(span))
        return image

    async def write_coils(self, address: int, values: Sequence[bool]) -> None:
        c, what = self._client, f"write coil {address}" + (f"..{address + len(values) - 1}" if len(values) > 1 else "")
        if len(values) == 1:
            await self._request(what, lambda: c.write_coil(address, bool(values[0]), device_id=self.unit))
        else:
            await self._request(what, lambda: c.write_coils(address, [bool(v) for v in values], device_id=self.unit))

    async def write_registers(self, address: int, values: Sequence[int]) -> None:
        c = self._client
        what = f"write holding_register {address}" + (f"..{address + len(values) - 1}" if len(values) > 1 else "")
        if len(values) == 1:
            await self._request(what, lambda: c.write_register(address, int(values[0]), device_id=self.unit))
        else:
            await self._request(what, lambda: c.write_registers(address, [int(v) for v in values], device_id=self.unit))


class ModbusLink:
    """A driver's connection to one Modbus TCP unit, reconnecting with back-off."""

    def __init__(
        self,
        *,
        host: str,
        port: int,
        unit: int,
        options: LinkOptions,
        device: str,
        on_connect: Callable[[ModbusIO], Awaitable[None]] | None = None,
        on_connect_budget: float = 0.0,
    ) -> None:
        self.host, self.port, self.unit = host, port, unit
        self.options = options
        self.device = device
        self._on_connect = on_connect
        self._on_connect_budget = on_connect_budget  # seconds on_connect may take beyond its requests
        self._executor = LoopExecutor(f"modbus-{device}", device)
        # the rest is touched on the loop only, and reset with it
        self._client: Any = None
        self._lost: asyncio.Event | None = None
        self._locks: dict[str, asyncio.Lock] = {}
        self._reconnect = Reconnect(options.backoff_min, options.backoff_max)
        self.connects = 0  # successful (re)connects, for tests and the journal
        self.errors: Any = None  # pymodbus.exceptions, imported in connect()

    # --- lifecycle, from any thread ---------------------------------------------------------------
    def connect(self) -> None:
        pymodbus = require("pymodbus")
        require("pymodbus.client")
        self.errors = require("pymodbus.exceptions")
        self._client_class = pymodbus.client.AsyncModbusTcpClient
        self._executor.start()
        try:
            budget = self.options.connect_timeout + self.options.timeout * 4 + self._on_connect_budget + 1.0
            self._executor.submit(self._connect_now(), budget, "connect")
        except DeviceError:
            self.close()
            raise

    def close(self) -> None:
        if self._executor.close(self._shutdown):
            self._client, self._lost, self._locks = None, None, {}  # asyncio objects die with their loop

    def lock(self, name: str) -> asyncio.Lock:
        """A lock of this link's loop, for steps that must not interleave (a command handshake)."""
        if name not in self._locks:
            self._locks[name] = asyncio.Lock()
        return self._locks[name]

    @property
    def is_open(self) -> bool:
        return self._executor.is_open

    def call(
        self, what: str, fn: Callable[[ModbusIO], Awaitable[T]], requests: int = 1, extra: float = 0.0, now: bool = False
    ) -> T:
        """Run ``fn`` on the live connection; ``requests`` (and ``extra`` seconds) bound the caller's wait.
        ``now`` reconnects at once if the link is down, back-off or not (for the last step at close)."""
        budget = self.options.connect_timeout + self.options.timeout * (requests + 4) + extra + self._on_connect_budget + 1.0
        return self._executor.submit(self._run(what, fn, now), budget, what)

    # --- on the loop -----------------------------------------------------------------------------
    async def _connect_now(self) -> None:
        self._reconnect.try_now()
        await self._ensure("connect")

    async def _shutdown(self) -> None:
        self._drop()
        for _ in range(3):
            await asyncio.sleep(0)  # let the transport's close callbacks run and release the socket

    def _drop(self) -> None:
        client, self._client = self._client, None
        if client is not None:
            client.close()

    def _down(self, why: str) -> None:
        self._drop()
        if self._reconnect.failed(why):
            _log.warning("modbus link down", device=self.device, host=self.host, port=self.port, why=why)

    async def _ensure(self, what: str) -> ModbusIO:
        async with self.lock("connect"):
            if self._client is not None and self._client.connected and not self._lost.is_set():
                return ModbusIO(self, self._client)
            if self._client is not None:
                self._down("the device closed the connection")
            wait = self._reconnect.wait_left()
            if wait > 0:
                raise DeviceUnavailable(
                    f"{what}: no link to {self.host}:{self.port} ({self._reconnect.why_down}); next attempt in {wait:.2f} s",
                    device=self.device,
                )
            lost = asyncio.Event()
            client = self._client_class(
                self.host,
                port=self.port,
                name=self.device,
                timeout=max(self.options.connect_timeout, self.options.timeout),
                retries=0,
                reconnect_delay=0,  # reconnecting is this link's job, with its own back-off
                trace_connect=lambda up: None if up else lost.set(),
            )
            t0 = time.monotonic()
            try:
                up = await asyncio.wait_for(client.connect(), self.options.connect_timeout)
            except TimeoutError:
                up = False
            if not up:
                client.close()
                if time.monotonic() - t0 < self.options.connect_timeout * 0.9:
                    why = f"cannot connect to {self.host}:{self.port} (refused or unreachable)"
                else:
                    why = f"cannot connect to {self.host}:{self.port}: no answer within {self.options.connect_timeout:g} s"
                self._down(why)
                raise DeviceUnavailable(f"{what}: {why}", device=self.device)
            self._client, self._lost = client, lost
            io = ModbusIO(self, client)
            if self._on_connect is not None:
                try:
                    await self._on_connect(io)
                except DeviceError as exc:
                    self._down(f"safe-state step after connecting failed: {exc}")
                    raise DeviceUnavailable(f"{what}: connected, but the safe-state step failed: {exc}", device=self.device) from None
            if self._reconnect.succeeded() or self.connects == 0:
                _log.info("modbus link up", device=self.device, host=self.host, port=self.port, unit=self.unit)
            self.connects += 1
            return io

    async def _run(self, what: str, fn: Callable[[ModbusIO], Awaitable[T]], now: bool = False) -> T:
        if now:
            self._reconnect.try_now()
        io = await self._ensure(what)
        lost = self._lost
        work = asyncio.ensure_future(fn(io))
        watch = asyncio.ensure_future(lost.wait())
        try:
            done, _ = await asyncio.wait({work, watch}, return_when=asyncio.FIRST_COMPLETED)
        except asyncio.CancelledError:
            work.cancel()
            raise
        finally:
            watch.cancel()
        if work in done:
            try:
                return work.result()
            except (DeviceTimeout, DeviceUnavailable) as exc:
                self._down(str(exc))
                raise
            except DeviceError:
                raise
            except Exception as exc:  # a library error the mapping above does not know: trust nothing
                self._down(repr(exc))
                raise DeviceUnavailable(f"{what}: unexpected error on the link: {exc!r}", device=self.device) from exc
        work.cancel()
        with suppress(BaseException):
            await work
        self._down("the device closed the connection")
        raise DeviceUnavailable(f"{what}: the link to {self.host}:{self.port} dropped", device=self.device)
