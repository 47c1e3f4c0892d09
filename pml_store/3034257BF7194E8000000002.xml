<?xml version="1.0" encoding="UTF-8"?>
<!-- urn:epc:id:sgtin:0614141.812346.2 - small box, 90 x 60 x 40 mm.
     Lower-case labels in another order and no UNIT (the configured default, mm): both allowed. -->
<PML>
  <EPC>3034257BF7194E8000000002</EPC>
  <VAL LABEL="height">40</VAL>
  <VAL LABEL="length">90</VAL>
  <VAL LABEL="width">60</VAL>
</PML>
