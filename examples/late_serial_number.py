"""A serial number that arrives late: 801 with an empty SN, 804 mid-measurement, 805.

Often the part's serial number is not known when the measurement starts: the robot
reads the part's barcode on the way, between two features. The KRL program then
starts the task with an empty ``Piece_SN``, gives the scanned code with
``MSR_Set_Piece_Info`` while the task is still open, and may later ask Mech-Metrics
to show that part with ``MSR_View_Piece_Data``::

    python examples/late_serial_number.py                               # in-process
    python examples/late_serial_number.py --host 127.0.0.1 --port 4000  # running server

(a running server: ``mmkuka emulator --cell teaching``)
"""

from __future__ import annotations

import contextlib
import sys

from _common import example_parser, halt_unless, parse_args, server_from_args, show

from mmkuka import (
    MSR_SW_PROJ,
    MM_Init_Socket,
    MSR_End_Measure,
    MSR_Measure_Feature,
    MSR_Set_Piece_Info,
    MSR_Start_Measure,
    MSR_View_Piece_Data,
)

PART = 1


def scan_barcode() -> str:
    """Stand-in for the barcode reader the robot holds the part under.

    Piece_Sn must be 1..30 ASCII letters or digits: a real program would check the
    scanned text before sending it (mmkuka refuses anything else before sending).
    """
    return "ert"  # the serial number of the seed's KRL call examples


def main(argv: list[str] | None = None) -> int:
    args = parse_args(example_parser(__doc__), argv)

    with contextlib.ExitStack() as stack:
        host, port, emulator = server_from_args(stack, args)

        # KRL: MM_Init_Socket("XML_Kuka_MSR",20,30,60) -- loads the XML, connects nowhere.
        session = MM_Init_Socket("XML_Kuka_MSR", 20, 30, 60, host=host, port=port)
        stack.callback(session.close)
        MSR_Status = MSR_SW_PROJ(PART, 1)  # KRL: MSR_SW_PROJ(1,1,MSR_Status)
        show(session, MSR_Status)
        halt_unless(MSR_Status, 8105)

        # KRL: MSR_Start_Measure(1,"zcl","",1,0,0,0,0,0,0,0,0,MSR_Continuous_Mode,MSR_Status)
        # An empty Piece_SN is allowed here (and only here). On the wire the empty
        # field keeps its place: "801,1,zcl,,1,...". Qc_Mode 1 = full inspection;
        # the eight customs are always sent, 0 when the program has none.
        MSR_Continuous_Mode, MSR_Status = MSR_Start_Measure(PART, "zcl", "", 1)
        show(session, MSR_Status, MSR_Continuous_Mode=MSR_Continuous_Mode)
        halt_unless(MSR_Status, 8100)

        MSR_Status = MSR_Measure_Feature(PART, 1)  # KRL: MSR_Measure_Feature(1,1,MSR_Status)
        show(session, MSR_Status)
        halt_unless(MSR_Status, 8101)

        # The robot passes the barcode reader between feature 1 and feature 2.
        Piece_Sn = scan_barcode()
        print(f"  (barcode reader: {Piece_Sn!r})")
        # KRL: MSR_Set_Piece_Info(1,"ert",MSR_Status) -- only while the task is open
        # (between 801 and 803; afterwards the emulator answers 8005). A second 804
        # would replace the SN again.
        MSR_Status = MSR_Set_Piece_Info(PART, Piece_Sn)
        show(session, MSR_Status)
        halt_unless(MSR_Status, 8103)

        for Index_Num in (2, 3):
            MSR_Status = MSR_Measure_Feature(PART, Index_Num)
            show(session, MSR_Status)
            halt_unless(MSR_Status, 8101)

        # KRL: MSR_End_Measure(1,Judge,Failed_Count[],MSR_Status). The part is stored
        # under the SN it has *now*: "ert", not the empty one it started with.
        Judge, Failed_Count, MSR_Status = MSR_End_Measure(PART)
        show(session, MSR_Status, Judge=Judge, Failed_Count=Failed_Count)
        halt_unless(MSR_Status, 8102)

        # KRL: MSR_View_Piece_Data(1,"ert",MSR_Status) -- show that finished part in
        # Mech-Metrics' main view (e.g. for the operator at the reject station).
        MSR_Status = MSR_View_Piece_Data(PART, Piece_Sn)
        show(session, MSR_Status)
        halt_unless(MSR_Status, 8104)

        # 805 finds only finished parts, by SN: one never measured answers 8004.
        MSR_Status = MSR_View_Piece_Data(PART, "NOSUCH1")
        show(session, MSR_Status)
        halt_unless(MSR_Status, 8004)

        if emulator is not None:
            record, view = emulator.history[-1], emulator.main_view
            shown = view.sn if view is not None else None
            print(
                f"emulator: part {record.part_id} stored with SN {record.sn!r} "
                f"(Judge {record.judge}); main view: SN {shown!r}"
            )

    print(f"late serial number {Piece_Sn!r}: set by 804 mid-measurement, viewed by 805")
    return 0


if __name__ == "__main__":
    sys.exit(main())
